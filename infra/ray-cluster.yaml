# The paper's cluster as a Ray cluster launcher config: 32 V100s for the simulators (4 nodes x 8) and
# 8 H100s for the learners (1 node x 8), with a head node that runs the driver, Ray's services and
# nothing else. `ray up infra/ray-cluster.yaml`, then submit pipelines/full.py (infra/README.md).
#
# Provider: AWS, because it offers both node kinds as stock instance types: p3.16xlarge (8x V100 16 GB,
# 64 vCPU, 488 GiB) and p5.48xlarge (8x H100 80 GB, 192 vCPU, 2 TiB); on GCP the same layout is
# n1-highmem-64 + 8x nvidia-tesla-v100 and a3-highgpu-8g.
#
# Checked by tests/test_infra.py against the installed Ray's autoscaler schema (ray-schema.json) and
# ray's own validate_config, and its node types against every bundle the paper configs request
# (clear/cluster/resource_fit.py). Never launched from this repository.
cluster_name: clear-paper

# 4 simulator nodes + 1 learner node.
max_workers: 5
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  # One zone: NCCL between the learners and the simulator traffic stay in it (and GPU capacity is zonal).
  availability_zone: us-west-2a
  # No public addresses: the launcher reaches the nodes over the VPC, so run `ray up` from a host inside
  # it (a bastion or a VPN). The nodes go into the private subnets named in node_config below.
  use_internal_ips: true
  # Terminate, not stop, on scale-down: a stopped GPU node still bills its disk and may not restart.
  cache_stopped_nodes: false
  # The launcher's own group: all traffic between the cluster's nodes, and SSH (which, with private
  # subnets, only hosts inside the VPC can reach). No other inbound rule: no port is opened publicly.
  security_group:
    GroupName: clear-paper

auth:
  ssh_user: ubuntu

# Every command runs in this image (Python 3.11, the Ray version tests/test_infra.py validated against,
# CUDA); the launcher adds the NVIDIA runtime on GPU hosts. --net=host is the launcher's default.
docker:
  image: rayproject/ray:2.60.1-py311-gpu
  head_image: rayproject/ray:2.60.1-py311
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536

available_node_types:
  head:
    # No work on the head: 0 CPUs for tasks and actors, so no simulator or learner lands beside the GCS,
    # the dashboard and the pipeline's driver (which Ray starts there with 0 CPUs itself).
    resources: {"CPU": 0}
    node_config:
      InstanceType: m5.4xlarge
      SubnetIds: &private_subnets [subnet-REPLACE-WITH-A-PRIVATE-SUBNET]  # no public IP on launch
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 256, VolumeType: gp3}

  simulator_v100:
    # Fixed size (min = max): a simulator actor waiting for a node to boot and pull the image would
    # spend its restart_timeout_s on it, and the learners wait for all simulators anyway.
    min_workers: 4
    max_workers: 4
    # Declared rather than left to detection so the autoscaler plans with them and the fit check sees
    # them. accelerator_type:V100 is what Ray advertises on a V100 node itself, always 1 per node: the
    # paper config pins its simulators with 0.001 of it. sim: one slot per V100 for configs that pin by
    # the project's default `sim` tag (one actor per GPU, hosting its two CARLA servers).
    resources: {"CPU": 64, "GPU": 8, "sim": 8, "accelerator_type:V100": 1}
    node_config:
      InstanceType: p3.16xlarge
      SubnetIds: *private_subnets
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 512, VolumeType: gp3}

  learner_h100:
    min_workers: 1
    max_workers: 1
    # learner: 8, one per H100. The learners ask for 1 `learner` each; accelerator_type:H100 (1 per node,
    # whatever the GPU count) could hold only one of them.
    resources: {"CPU": 192, "GPU": 8, "learner": 8, "accelerator_type:H100": 1}
    node_config:
      InstanceType: p5.48xlarge
      SubnetIds: *private_subnets
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 1024, VolumeType: gp3}

head_node_type: head

# Remote path: local path (relative to where `ray up` runs: the repository root).
file_mounts:
  # Ray token authentication: every node needs the cluster's token. Create it once on the machine you
  # launch from (`ray get-auth-token --generate` writes ~/.ray/auth_token); the launcher copies it over SSH.
  "~/.ray/auth_token": "~/.ray/auth_token"
  # The project, so every node can install its dependencies (the code a job runs is what
  # `ray job submit --working-dir .` uploads; that copy comes first on sys.path).
  "~/clear": "."
rsync_exclude: [".git", ".venv", "runs", "mlruns", "mlartifacts", "mlflow.db", "results", "**/__pycache__"]

setup_commands:
  - chmod 600 ~/.ray/auth_token  # the token is the cluster's credential: owner-only, as Ray writes it
  - pip install -e "$HOME/clear[carla]"
  # Shared storage every node reaches (runs_root, checkpoints, datasets, model weights), e.g. EFS:
  # - sudo mkdir -p /mnt/clear && sudo mount -t nfs4 -o nfsvers=4.1 fs-REPLACE.efs.us-west-2.amazonaws.com:/ /mnt/clear

# RAY_AUTH_MODE=token on every node: Ray 2.60 turns token auth on only when it finds a token, and
# silently runs without when it does not; set explicitly, a missing token stops `ray start` instead.
# The dashboard (and with it the job API, port 8265) binds the head's private address: the Ray Train
# controller and the state API are reached from the other nodes, so not loopback; not 0.0.0.0 either
# (the docker bridge and any other interface stay unbound). Reach it from inside the VPC
# (`ray get-head-ip infra/ray-cluster.yaml`), or over an SSH tunnel to that address.
head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; export RAY_AUTH_MODE=token;
    ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml
    --dashboard-host=$(hostname -I | cut -d' ' -f1)

worker_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; export RAY_AUTH_MODE=token;
    ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
