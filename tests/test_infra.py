"""infra/: the cluster files are valid for the tools that read them, keep the security defaults, and
hold every bundle the paper-scale configs request (clear/cluster/resource_fit.py).

Cheap on purpose: no Ray started, no network, no cluster. The launcher YAML is checked against the
installed Ray's autoscaler schema and its validate_config; the KubeRay manifests against KubeRay's CRD
schemas vendored in tests/data/kuberay/ (README there: version, licence).
"""

import configparser
import copy
import json
import re
import shlex
import shutil
import subprocess
from pathlib import Path, PurePosixPath

import jsonschema
import pytest
import ray
import yaml

from clear.cluster.cluster_files import Cluster, ClusterFileError, NodeType, launcher_cluster, load_cluster
from clear.cluster.resource_fit import (
    Demand,
    check_fit,
    check_stages,
    finetune_demands,
    pipeline_demands,
    prep_demands,
    pretrain_demands,
)
from clear.config import load_config, to_dict
from pipelines.finetune import FinetuneConfig
from pipelines.full import FullConfig
from pipelines.prep import PrepConfig
from pipelines.pretrain import PretrainConfig

ROOT = Path(__file__).resolve().parents[1]
LAUNCHER = ROOT / "infra" / "ray-cluster.yaml"
LAUNCHER_CARLA = ROOT / "infra" / "ray-cluster-carla.yaml"  # the same cluster, CARLA servers on the V100 nodes
LAUNCHERS = [LAUNCHER, LAUNCHER_CARLA]
RAYCLUSTER = ROOT / "infra" / "kuberay" / "raycluster.yaml"
RAYJOB = ROOT / "infra" / "kuberay" / "rayjob.yaml"
FULL_PAPER = ROOT / "infra" / "full_paper.yaml"
FINETUNE_PAPER = ROOT / "pipelines" / "configs" / "finetune_paper.yaml"
PRETRAIN_PAPER = ROOT / "pipelines" / "configs" / "pretrain_paper.yaml"
PREP_PAPER = ROOT / "pipelines" / "configs" / "prep_paper.yaml"
CRD_SCHEMAS = ROOT / "tests" / "data" / "kuberay"
CLUSTER_FILES = [LAUNCHER, RAYCLUSTER]


def _yaml(path):
    return yaml.safe_load(path.read_text())


def _rayjob_command():
    """The RayJob's entrypoint as (config file, overrides), the config file taken from this checkout."""
    args = shlex.split(_yaml(RAYJOB)["spec"]["entrypoint"])
    assert args[:2] == ["python", "/home/ray/clear/pipelines/full.py"] and args[2] == "--config", args
    assert args[3] == "/home/ray/clear/" + str(FULL_PAPER.relative_to(ROOT)), "the image holds the repo there"
    return FULL_PAPER, args[4:]


@pytest.fixture(scope="module")
def job_config():
    """The FullConfig the RayJob runs (its command line, parsed the way full.py parses it)."""
    path, overrides = _rayjob_command()
    return load_config(FullConfig, path, overrides)


# --- the launcher YAML ------------------------------------------------------------------------------


@pytest.mark.parametrize("launcher", LAUNCHERS, ids=lambda p: p.name)
def test_launcher_yaml_matches_the_installed_rays_autoscaler_schema(launcher):
    from ray.autoscaler._private.util import prepare_config, validate_config

    config = _yaml(launcher)
    schema = json.loads((Path(ray.__file__).parent / "autoscaler" / "ray-schema.json").read_text())
    jsonschema.validate(config, schema)
    # What `ray up` does before it talks to the cloud: merge the provider's defaults, validate again.
    validate_config(prepare_config(copy.deepcopy(config)))


@pytest.mark.parametrize("launcher", LAUNCHERS, ids=lambda p: p.name)
def test_launcher_yaml_keeps_the_security_defaults(launcher):
    config = _yaml(launcher)
    assert config["provider"]["use_internal_ips"] is True  # no public addresses
    assert set(config["provider"]["security_group"]) == {"GroupName"}  # no extra inbound rule
    for name, node in config["available_node_types"].items():
        assert node["node_config"]["SubnetIds"], f"{name}: no private subnet"
    assert "~/.ray/auth_token" in config["file_mounts"]
    head = " ".join(config["head_start_ray_commands"])
    workers = " ".join(config["worker_start_ray_commands"])
    for commands in (head, workers):  # explicit, so a missing token stops `ray start` instead of disabling auth
        assert "export RAY_AUTH_MODE=token;" in commands
    dashboard = head.split("--dashboard-host=")[1].split()[0]
    assert dashboard not in ("0.0.0.0", "localhost", "127.0.0.1") and "hostname -I" in head
    assert config["available_node_types"][config["head_node_type"]]["resources"] == {"CPU": 0}


def test_launcher_and_kuberay_describe_the_same_cluster():
    launcher, kuberay = load_cluster(LAUNCHER), load_cluster(RAYCLUSTER)
    assert launcher.head.resources == kuberay.head.resources == {"CPU": 0}

    def shape(cluster):  # the CPU counts differ (a pod leaves room for the kubelet); the tags and GPUs may not
        return sorted(
            (t.max_count, sorted((k, v) for k, v in t.resources.items() if k != "CPU")) for t in cluster.workers
        )

    assert shape(launcher) == shape(kuberay)
    gpus = {t.name: t.max_count * t.resources["GPU"] for t in launcher.workers}
    assert gpus == {"simulator_v100": 32, "learner_h100": 8}  # the paper: 32 V100s for simulators, 8 H100s


def _supervisor_command(node_type: dict) -> list[str]:
    """The carla_servers command line a node type's setup commands start (its redirections dropped)."""
    (line,) = [c for c in node_type["worker_setup_commands"] if "clear.cluster.carla_servers" in c]
    words = shlex.split(line)
    words = words[: next(i for i, w in enumerate(words) if w.startswith(">"))]
    assert words[:3] == ["setsid", "nohup", "python"] and words[3:5] == ["-m", "clear.cluster.carla_servers"]
    return words[5:]


def test_the_carla_launcher_is_the_base_cluster_plus_carla_on_the_simulator_nodes():
    base, carla = _yaml(LAUNCHER), _yaml(LAUNCHER_CARLA)
    simulators = carla["available_node_types"]["simulator_v100"]
    extra = {key: simulators.pop(key) for key in ("docker", "worker_setup_commands")}
    assert carla.pop("cluster_name") != base.pop("cluster_name")
    assert carla == base, "infra/ray-cluster-carla.yaml drifted from infra/ray-cluster.yaml"
    # A node type's setup commands replace the global ones: the token stays owner-only, the project installed.
    assert extra["worker_setup_commands"][: len(base["setup_commands"])] == base["setup_commands"]
    assert "worker_image" in extra["docker"] and "NVIDIA_DRIVER_CAPABILITIES=all" in " ".join(
        extra["docker"]["worker_run_options"]
    )
    assert "carla_servers" not in json.dumps(base)  # highway-env clusters start no CARLA


def test_the_carla_launchers_servers_are_the_ones_the_env_and_the_fit_check_expect(tmp_path, capsys):
    """The supervisor's command line parses (as the CLI parses it) into one server per env slot: as many
    as a node's GPUs x 2, on the ports CarlaDriveEnv connects to; the paper pipeline on CARLA then fits."""
    from clear.cluster.carla_servers.cli import _build_parser, load_cli_config, main
    from clear.envs.carla.config import CarlaBackendConfig

    simulators = _yaml(LAUNCHER_CARLA)["available_node_types"]["simulator_v100"]
    args = _supervisor_command(simulators)
    assert main([*args, "--dry-run"]) == 0
    servers = capsys.readouterr().out.splitlines()
    supervisor = load_cli_config(_build_parser().parse_args(args))
    assert len(servers) == 16 == simulators["resources"]["GPU"] * supervisor.servers_per_gpu
    assert supervisor.gpus == list(range(int(simulators["resources"]["GPU"])))
    env = CarlaBackendConfig()
    assert (supervisor.base_port, supervisor.port_stride) == (env.connection.port, env.port_stride)

    routes = tmp_path / "routes.xml"
    routes.write_text(CARLA_ROUTES)
    carla = ["env.backend=carla", f"env.carla.route_files.train={routes}", f"env.carla.servers_per_host={len(servers)}"]
    config = load_config(FinetuneConfig, FINETUNE_PAPER, carla)
    assert check_fit("finetune", finetune_demands(config), load_cluster(LAUNCHER_CARLA)).ok


# --- the KubeRay manifests --------------------------------------------------------------------------


def strict_schema(schema):
    """The CRD schema with unknown fields rejected, as `kubectl apply`'s strict field validation does
    (a structural schema otherwise lets the API server drop them silently: a typo'd key would vanish)."""
    if isinstance(schema, list):
        return [strict_schema(item) for item in schema]
    if not isinstance(schema, dict):
        return schema
    out = {key: strict_schema(value) for key, value in schema.items()}
    if (
        "properties" in schema
        and "additionalProperties" not in schema
        and not schema.get("x-kubernetes-preserve-unknown-fields")
    ):
        out["additionalProperties"] = False
    return out


def _crd_validator(kind):
    schema = json.loads((CRD_SCHEMAS / f"{kind}.schema.json").read_text())
    return jsonschema.Draft7Validator(strict_schema(schema))


@pytest.mark.parametrize(("path", "kind"), [(RAYCLUSTER, "raycluster"), (RAYJOB, "rayjob")])
def test_kuberay_manifest_matches_kuberays_crd_schema(path, kind):
    manifest = _yaml(path)
    assert manifest["apiVersion"] == "ray.io/v1"
    errors = [f"{'.'.join(map(str, e.absolute_path))}: {e.message}" for e in _crd_validator(kind).iter_errors(manifest)]
    assert not errors, errors


def test_crd_validation_catches_a_typo_and_a_non_string_ray_start_param():
    validator = _crd_validator("raycluster")
    typo = _yaml(RAYCLUSTER)
    typo["spec"]["workerGroupSpecs"][0]["rayStartParam"] = typo["spec"]["workerGroupSpecs"][0].pop("rayStartParams")
    assert any("rayStartParam" in e.message for e in validator.iter_errors(typo))
    number = _yaml(RAYCLUSTER)
    number["spec"]["headGroupSpec"]["rayStartParams"]["num-cpus"] = 0  # KubeRay wants "0"
    assert any(list(e.absolute_path)[-1] == "num-cpus" for e in validator.iter_errors(number))


def test_kuberay_manifests_keep_the_security_defaults_and_point_at_each_other():
    cluster, job = _yaml(RAYCLUSTER), _yaml(RAYJOB)
    spec = cluster["spec"]
    assert spec["authOptions"] == {"mode": "token"} and spec["rayVersion"] == ray.__version__
    head = spec["headGroupSpec"]
    assert head["serviceType"] == "ClusterIP" and head["rayStartParams"]["num-cpus"] == "0"
    for group in [head, *spec["workerGroupSpecs"]]:
        assert all(isinstance(v, str) for v in group["rayStartParams"].values()), group["rayStartParams"]
    assert job["spec"]["clusterSelector"] == {"ray.io/cluster": cluster["metadata"]["name"]}
    assert not any(op in job["spec"]["entrypoint"] for op in ("&&", ";", "|")), "KubeRay appends it after --"


def test_kuberay_resources_string_is_read_as_the_operator_reads_it():
    learner = load_cluster(RAYCLUSTER).workers[1]
    assert learner.resources == {"CPU": 180, "GPU": 8, "learner": 8, "accelerator_type:H100": 1}
    manifest = _yaml(RAYCLUSTER)
    group = manifest["spec"]["workerGroupSpecs"][1]
    group["rayStartParams"]["resources"] = '"{\\"learner\\": 8}"'  # KubeRay samples' shell-escaped form
    del group["rayStartParams"]["num-gpus"]  # the operator then takes nvidia.com/gpu from the limits
    from clear.cluster.cluster_files import kuberay_cluster

    assert kuberay_cluster(manifest).workers[1].resources == {"CPU": 180, "GPU": 8, "learner": 8}


# --- the configs the cluster runs -------------------------------------------------------------------


def test_full_paper_config_is_the_paper_stage_configs(job_config):
    full = load_config(FullConfig, FULL_PAPER, [])
    finetune = load_config(FinetuneConfig, FINETUNE_PAPER, [])
    pretrain = load_config(PretrainConfig, PRETRAIN_PAPER, [])
    prep = load_config(PrepConfig, PREP_PAPER, [])
    # Not compared: the paths (runs_root, the inputs the pipeline wires), and the sections the pipeline's
    # stages share (compared below).
    skip = {"runs_root", "cluster", "tracking", "pretrain_checkpoint", "data_dir"}
    for section, paper in (("finetune", finetune), ("pretrain", pretrain), ("prep", prep)):
        ours, theirs = to_dict(getattr(full, section)), to_dict(paper)
        differ = {k: (ours[k], theirs[k]) for k in ours if k not in skip and ours[k] != theirs[k]}
        assert not differ, f"infra/full_paper.yaml's {section} differs from {section}_paper.yaml: {differ}"
    assert to_dict(full.cluster) == to_dict(finetune.cluster)
    assert to_dict(full.tracking) == to_dict(finetune.tracking)
    assert pretrain.cluster.learner_resource == full.cluster.learner_resource
    # prep's tasks ask for the sim tag (8 per simulator node), alone and inside full.py, not the shared
    # cluster.simulator_resource (accelerator_type:V100: one per node).
    assert prep.shard_resource == full.prep.shard_resource == "sim" != full.cluster.simulator_resource
    # The RayJob changes only paths on top of it.
    assert job_config.runs_root == "/mnt/clear/runs"
    assert job_config.pretrain.model.pretrained_path == "/mnt/clear/models/InternVL3-1B"


def test_paper_configs_feed_the_vla_the_papers_two_448_tiles(job_config):
    from clear.models.vla_backbone import internvl3_1b_backbone_config

    tile = internvl3_1b_backbone_config().vision_config.image_size  # InternViT-300M-448px
    tile = tile[0] if isinstance(tile, (list, tuple)) else tile
    pretrain = load_config(PretrainConfig, PRETRAIN_PAPER, []).model
    assert (pretrain.num_tiles, pretrain.image_height, pretrain.image_width) == (2, tile, 2 * tile) == (2, 448, 896)
    finetune_env = load_config(FinetuneConfig, FINETUNE_PAPER, []).env
    prep_env = load_config(PrepConfig, PREP_PAPER, []).env
    for env in (finetune_env, prep_env, job_config.prep.env, job_config.finetune.env, job_config.evaluate.env):
        assert (env.image_height, env.image_width) == (448, 896)
        # The local default's view (128 x 64 px at 2 px/m), only sharper: the same metres on screen.
        assert env.image_width / env.pixels_per_metre == 128 / 2.0
    assert (job_config.pretrain.model.image_height, job_config.pretrain.model.image_width) == (448, 896)


@pytest.mark.parametrize("cluster_file", CLUSTER_FILES, ids=lambda p: p.name)
def test_every_stage_of_the_paper_pipeline_fits_the_cluster(cluster_file, job_config):
    reports = check_stages(pipeline_demands(job_config), load_cluster(cluster_file))
    assert all(r.ok for r in reports.values()), "\n".join(r.describe() for r in reports.values())
    finetune = reports["finetune"].placed
    sim_node, learner_node = (t.name for t in load_cluster(cluster_file).workers)
    # 32 one-GPU simulator actors over the 4 V100 nodes, the 8 learners on the one H100 node; nothing on the head.
    assert finetune["finetune.simulators"] == {sim_node: 32}
    assert finetune["finetune.learners"] == {learner_node: 8}
    assert reports["pretrain"].placed["pretrain.learners"] == {learner_node: 8}


@pytest.mark.parametrize("cluster_file", CLUSTER_FILES, ids=lambda p: p.name)
def test_fit_check_rejects_one_h100_tag_per_learner(cluster_file):
    """The bug the paper config had: each of 8 learners asked for 1 of accelerator_type:H100, which Ray
    gives once per node, so 7 of them would wait forever for a node that never comes."""
    old = load_config(FinetuneConfig, FINETUNE_PAPER, ["cluster.learner_resource=accelerator_type:H100"])
    report = check_fit("finetune", finetune_demands(old), load_cluster(cluster_file))
    assert not report.ok and report.unplaced == {"finetune.learners": 7}
    assert "'accelerator_type:H100' runs out" in report.reasons["finetune.learners"]
    assert "once per node" in report.reasons["finetune.learners"]


@pytest.mark.parametrize(
    ("overrides", "demand", "reason"),
    [
        # 2 GPUs per simulator: 64 GPUs asked of the 32 V100s
        (["simulators.num_gpus_per_actor=2"], "finetune.simulators", "'GPU' runs out: 32 x 2 = 64 needed"),
        # a tag no node advertises
        (["cluster.simulator_resource=accelerator_type:A100"], "finetune.simulators", "no node type offers"),
        # a learner bigger than a whole node
        (["cpus_per_learner=256"], "finetune.learners", "each bundle needs 256 'CPU'"),
    ],
)
def test_fit_check_names_what_does_not_fit(overrides, demand, reason):
    config = load_config(FinetuneConfig, FINETUNE_PAPER, overrides)
    report = check_fit("finetune", finetune_demands(config), load_cluster(LAUNCHER))
    assert demand in report.unplaced and reason in report.reasons[demand], report.describe()


def test_fit_check_packs_stages_on_their_own_and_keeps_the_head_free():
    node = NodeType("gpu", {"CPU": 8, "GPU": 2, "learner": 2}, 1)
    cluster = Cluster("test", NodeType("head", {"CPU": 0}, 1), (node,))
    pretrain = load_config(PretrainConfig, PRETRAIN_PAPER, ["num_workers=2", "cpus_per_worker=4"])
    assert check_fit("pretrain", pretrain_demands(pretrain), cluster).ok
    # A 0-CPU bundle may use the head; a 1-CPU one may not.
    zero = check_fit("x", [Demand("board", {"CPU": 0.0}, 3), Demand("task", {"CPU": 1.0}, 8)], cluster)
    assert zero.placed["board"] == {"head": 3} and zero.placed["task"] == {"gpu": 8} and zero.ok
    # Fractions add up the way Ray adds them (1/10000 units): 10000 x 0.0001 fills exactly one tag.
    tagged = NodeType("sim", {"CPU": 10_000, "accelerator_type:V100": 1}, 1)
    one = Cluster("test", NodeType("head", {"CPU": 0}, 1), (tagged,))
    assert check_fit("x", [Demand("sims", {"accelerator_type:V100": 0.0001}, 10_000)], one).ok
    assert not check_fit("x", [Demand("sims", {"accelerator_type:V100": 0.0001}, 10_001)], one).ok


def test_cluster_files_with_impossible_declarations_are_refused_by_key():
    config = _yaml(LAUNCHER)
    config["available_node_types"]["learner_h100"]["resources"]["accelerator_type:H100"] = 8
    with pytest.raises(ClusterFileError, match=r"available_node_types\.learner_h100\.resources\.accelerator_type:H100"):
        launcher_cluster(config)
    del config["available_node_types"]["learner_h100"]["resources"]
    with pytest.raises(ClusterFileError, match=r"available_node_types\.learner_h100\.resources: missing"):
        launcher_cluster(config)


def test_command_line_check_exits_nonzero_on_a_config_that_does_not_fit(capsys):
    from pipelines.fit_check import main

    config = ["--cluster", str(LAUNCHER), "--config", str(FULL_PAPER)]
    assert main(config) == 0
    assert main([*config, "cluster.learner_resource=accelerator_type:H100"]) == 1
    out = capsys.readouterr().out
    assert "pretrain.learners x8 -> learner_h100: 1; 7 DO NOT FIT" in out


CARLA_ROUTES = """<routes>
  <route id="0" town="Town12"><waypoint x="0" y="0" z="0"/><waypoint x="120" y="0" z="0"/></route>
  <route id="1" town="Town12"><waypoint x="0" y="0" z="0"/><waypoint x="60" y="0" z="0"/></route>
</routes>"""


@pytest.mark.parametrize("cluster_file", CLUSTER_FILES, ids=lambda p: p.name)
def test_on_carla_every_env_a_node_can_hold_needs_a_server_there(cluster_file, tmp_path):
    """A simulator node that Ray can give 8 two-env actors must run 16 CARLA servers (env.carla.servers_per_host),
    else the envs past the first find no free server and fail; prep's tasks (one env each) run 8 at a time."""
    routes = tmp_path / "routes.xml"
    routes.write_text(CARLA_ROUTES)
    carla = ["env.backend=carla", f"env.carla.route_files.train={routes}"]
    cluster = load_cluster(cluster_file)
    sim_node = cluster.workers[0].name

    def finetune(servers: int):
        config = load_config(FinetuneConfig, FINETUNE_PAPER, [*carla, f"env.carla.servers_per_host={servers}"])
        return check_fit("finetune", finetune_demands(config), cluster)

    def prep(servers: int):
        config = load_config(PrepConfig, PREP_PAPER, [*carla, f"env.carla.servers_per_host={servers}", "num_routes=2"])
        return check_fit("prep", prep_demands(config), cluster)

    short = finetune(15)
    assert not short.ok and not short.unplaced, short.describe()  # every actor has a node, not every env a server
    reason = short.short_of_servers["finetune.simulators"]
    assert f"a {sim_node} node can hold 8 of them x 2 CARLA envs = 16, but env.carla.servers_per_host is 15" in reason
    assert "TOO FEW CARLA SERVERS" in short.describe()
    assert finetune(16).ok, finetune(16).describe()
    assert not prep(7).ok and "8 of them x 1 CARLA envs = 8" in prep(7).short_of_servers["prep.drive_shard"]
    assert prep(8).ok
    # On highway-env nothing counts servers, whatever servers_per_host says.
    assert check_fit("finetune", finetune_demands(load_config(FinetuneConfig, FINETUNE_PAPER, [])), cluster).ok


# -- systemd units ------------------------------------------------------------------------------------------
UNITS = sorted((ROOT / "infra").rglob("*.service"))
MLFLOW_UNIT = ROOT / "infra" / "mlflow" / "mlflow-server.service"
MLFLOW_ENV_EXAMPLE = ROOT / "infra" / "mlflow" / "mlflow.env.example"


def _systemd_complaints(unit: Path) -> list[str]:
    result = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60
    )
    lines = (result.stdout + result.stderr).splitlines()
    complaint = re.compile(r"Unknown (key|section|lvalue)|Invalid|Failed to parse|bad-setting")
    return [line for line in lines if complaint.search(line)]


@pytest.mark.parametrize("path", UNITS, ids=lambda path: path.name)
def test_units_have_no_directive_systemd_rejects(path, tmp_path):
    """systemd's own parser (systemd-analyze verify), where installed: no unknown or invalid directive."""
    if not shutil.which("systemd-analyze"):
        pytest.skip("systemd-analyze is not installed")
    unit_name = path.name.replace("@.", "@carla-host-1.")  # a template is verified through an instance
    # The control: a misspelled directive must be reported, else this systemd-analyze cannot check anything here.
    broken = tmp_path / "broken" / unit_name
    broken.parent.mkdir()
    broken.write_text(path.read_text().replace("[Service]\n", "[Service]\nRestrt=always\n"))
    if not _systemd_complaints(broken):
        pytest.skip("systemd-analyze verify reports nothing here, not even a misspelled directive")
    unit = tmp_path / unit_name
    unit.write_text(path.read_text())
    assert _systemd_complaints(unit) == []


def test_every_unit_of_infra_is_checked():
    assert {p.name for p in UNITS} >= {"carla-servers.service", "carla-tunnel@.service", "mlflow-server.service"}


def _hidden_by(service: configparser.SectionProxy) -> list[PurePosixPath]:
    """The folders a unit's sandboxing hides from its process (systemd.exec: ProtectHome=, PrivateTmp=)."""
    hidden = []
    if service.get("ProtectHome", "no") in ("true", "yes", "tmpfs"):  # read-only keeps them readable
        hidden += [PurePosixPath(p) for p in ("/home", "/root", "/run/user")]
    if service.get("PrivateTmp", "no") in ("true", "yes"):
        hidden += [PurePosixPath(p) for p in ("/tmp", "/var/tmp")]  # a private, empty one instead
    return hidden


def test_the_mlflow_unit_can_read_the_password_file_its_env_example_names():
    """The database password lives in libpq's password file; the unit's sandbox must not hide it (it did:
    ~mlflow/.pgpass under ProtectHome=true), and the URI in the example carries no password."""
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    unit.read_string(MLFLOW_UNIT.read_text())
    settings = dict(
        line.split("=", 1) for line in MLFLOW_ENV_EXAMPLE.read_text().splitlines() if line and not line.startswith("#")
    )
    passfile = PurePosixPath(settings["PGPASSFILE"])
    assert passfile.is_absolute()
    for folder in _hidden_by(unit["Service"]):
        assert not passfile.is_relative_to(folder), f"{passfile} is hidden from the service by its sandbox"
    assert _hidden_by(unit["Service"]), "the unit lost its sandbox (ProtectHome / PrivateTmp)"
    credentials = settings["MLFLOW_BACKEND_STORE_URI"].split("://", 1)[1].split("@", 1)[0]
    assert ":" not in credentials, "a password in MLFLOW_BACKEND_STORE_URI"
