# The simulator nodes' image of infra/ray-cluster-carla.yaml: Ray 2.60.1 on Python 3.11 with CUDA, a CARLA
# server package in /opt/carla, and this project with its carla extra at /home/ray/clear.
# Build from the repository root (BuildKit reads infra/carla/Dockerfile.dockerignore), naming the CARLA
# 0.9.16 Linux package (CARLA_0.9.16.tar.gz from CARLA's release page, or a mirror you host):
#   docker build -f infra/carla/Dockerfile --build-arg CARLA_PACKAGE_URL=<url> -t <registry>/clear-carla:0.9.16 .
# 0.9.16 matches the client pinned by the carla extra (pyproject.toml). Not built by this repository's tests.
FROM rayproject/ray:2.60.1-py311-gpu
ARG CARLA_PACKAGE_URL
USER root
# Unreal Engine 4's run-time libraries (Vulkan loader, OpenMP, image codecs) as CARLA's Linux build
# instructions list them; the NVIDIA driver itself comes from the host (NVIDIA_DRIVER_CAPABILITIES=all).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libvulkan1 libomp5 xdg-user-dirs libsdl2-2.0-0 libjpeg8 libtiff5 wget \
 && rm -rf /var/lib/apt/lists/*
RUN test -n "$CARLA_PACKAGE_URL" || { echo "--build-arg CARLA_PACKAGE_URL=<CARLA_0.9.16.tar.gz> is required" >&2; exit 1; } \
 && mkdir -p /opt/carla \
 && wget -qO- "$CARLA_PACKAGE_URL" | tar -xz -C /opt/carla \
 && chown -R ray:users /opt/carla
# Unreal Engine refuses to run as root: the supervisor and its servers run as the image's user.
USER ray
# The route expert's dense routes use CARLA's GlobalRoutePlanner, shipped with the package's PythonAPI.
ENV PYTHONPATH=/opt/carla/PythonAPI/carla
COPY --chown=ray:users . /home/ray/clear
RUN pip install --no-cache-dir -e "/home/ray/clear[carla]"
