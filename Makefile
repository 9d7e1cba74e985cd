# Two commands for a fresh machine (see README):
#   make run   -> set up .venv and run the main job on the embedded local default
#   make test  -> set up .venv and run the test suite (make test-fast: without the service tests)
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# CPU torch first, pinned, so no multi-GB CUDA build is pulled in as a dependency.
TORCH_SPEC ?= torch==2.13.0
# Test workers (pytest-xdist, whole modules per worker). Most tests wait on process start-ups (Ray, MLflow,
# whole pipelines), so two workers overlap those waits on 2 cores; tests/conftest.py puts the longest modules
# first and makes the session's shared results once for both. TEST_WORKERS=0: serial.
TEST_WORKERS ?= 2
PARALLEL := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadscope --no-loadscope-reorder)

.PHONY: install chromium postgresql run demo test test-fast lint bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[test,lint]"
	touch $@

install: $(VENV)/.installed

run: install
	SDL_VIDEODRIVER=dummy $(PY) pipelines/full.py $(ARGS)

demo: install
	SDL_VIDEODRIVER=dummy $(PY) pipelines/sim_demo.py $(ARGS)

# Headless Chromium (Debian's package) for the MLflow UI check in tests/test_services.py; browser
# downloads are not possible here. apt-get update only when the package lists do not know chromium.
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  apt-cache show chromium >/dev/null 2>&1 || apt-get update -qq >/dev/null; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium fonts-liberation >/dev/null; }

# PostgreSQL's server binaries (Debian's postgresql-15) for tests/test_mlflow_postgres.py, which starts its own
# server as an unprivileged user; installed only where initdb is missing.
postgresql:
	@command -v initdb >/dev/null 2>&1 || test -x /usr/lib/postgresql/15/bin/initdb || { \
	  apt-cache show postgresql-15 >/dev/null 2>&1 || apt-get update -qq >/dev/null; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends postgresql-15 >/dev/null; }

test: install chromium postgresql
	SDL_VIDEODRIVER=dummy $(PY) -m pytest -q --durations=25 $(PARALLEL) $(ARGS)

# For local work: everything but the tests that start real services (a token-auth Ray head, MLflow
# servers, PostgreSQL, Chromium, moto's S3). make test and CI run those too.
test-fast: install
	SDL_VIDEODRIVER=dummy $(PY) -m pytest -q --durations=25 $(PARALLEL) -m "not service" $(ARGS)

# Lint, format check and type check; .ci/run runs it beside the tests.
lint: install
	$(PY) -m ruff check clear pipelines benchmarks tests scripts
	$(PY) -m ruff format --check clear pipelines benchmarks tests scripts
	$(PY) -m mypy

bench: install
	$(PY) -m pip install --quiet -e ".[test,lint,bench]"
	$(PY) benchmarks/sim_throughput.py
	$(PY) benchmarks/env_settings.py
	$(PY) benchmarks/vla_throughput.py
	$(PY) benchmarks/rl_throughput.py
	$(PY) benchmarks/scale_sim.py
	$(PY) benchmarks/vs_sb3.py
	$(PY) benchmarks/ppo_vs_sb3_update.py
	$(PY) benchmarks/expert_suites.py

clean:
	rm -rf $(VENV) runs mlflow.db
