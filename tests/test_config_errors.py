"""Config and input errors: one style (``config key 'section.key': ...``, the full dotted path), one line
and exit status 2 from every stage's command line, never a traceback.

The schema walk visits every nested section of every stage config, so a new section (or a nested
``validate()`` called without its prefix) fails here until it reports its keys in full.
"""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest

from clear.cluster.connection import ClusterConfig
from clear.config import (
    ConfigError,
    StageInputError,
    check,
    config_section,
    error_line,
    load_config,
    stage_main,
    validate_section,
)
from clear.envs.carla.config import CarlaBackendConfig
from clear.envs.carla.connection import CarlaConnectionConfig
from clear.envs.controller import ControllerConfig
from clear.envs.drive_env import DriveEnvConfig, HighwayBackendConfig
from clear.envs.labels import LabelConfig
from clear.envs.reward import RewardConfig
from clear.eval.ablation_arms import AblationConfig
from clear.eval.open_loop import OpenLoopConfig
from clear.eval.validation import ValidationConfig
from clear.eval.videos import VideoConfig
from clear.models.acting import PolicyConfig
from clear.models.vla_config import VLAConfig
from clear.rl.ppo import PPOConfig
from clear.rollout.preemption import PreemptionConfig
from clear.rollout.sim_pool import SimPoolConfig
from clear.rollout.stepper import CollectionConfig
from clear.runs.tracking import TrackingConfig
from pipelines import ablate, evaluate, finetune, full, prep, pretrain, sim_demo
from pipelines.ablate import AblateConfig, ReproductionConfig
from pipelines.evaluate import EvaluateConfig
from pipelines.finetune import FinetuneConfig
from pipelines.full import FullConfig
from pipelines.prep import PrepConfig
from pipelines.pretrain import OptimConfig, PretrainConfig
from pipelines.sim_demo import SimDemoConfig

ROOT = Path(__file__).resolve().parents[1]
STAGES = {
    "prep": (PrepConfig, prep),
    "pretrain": (PretrainConfig, pretrain),
    "finetune": (FinetuneConfig, finetune),
    "full": (FullConfig, full),
    "evaluate": (EvaluateConfig, evaluate),
    "ablate": (AblateConfig, ablate),
    "sim_demo": (SimDemoConfig, sim_demo),
}

# One value per config type that its validation (not the schema's type check) refuses: (key, override value).
BAD_VALUE: dict[type, tuple[str, str]] = {
    PrepConfig: ("num_routes", "1"),
    PretrainConfig: ("epochs", "0"),
    FinetuneConfig: ("total_samples", "0"),
    SimDemoConfig: ("episodes", "-1"),
    OptimConfig: ("lr", "0"),
    VLAConfig: ("preset", "gpt5"),
    PPOConfig: ("clip", "0"),
    PolicyConfig: ("hidden", "0"),
    DriveEnvConfig: ("policy_frequency", "0"),
    LabelConfig: ("speed_dt", "0"),
    SimPoolConfig: ("num_actors", "0"),
    PreemptionConfig: ("threshold", "1.5"),
    CollectionConfig: ("mode", "async"),
    ValidationConfig: ("every_samples", "-1"),
    ReproductionConfig: ("out_dir", "' '"),
    ClusterConfig: ("num_cpus", "0"),
    TrackingConfig: ("experiment", "' '"),
    EvaluateConfig: ("seeds", "0"),
    OpenLoopConfig: ("batch_size", "0"),
    VideoConfig: ("scale", "0"),
    AblationConfig: ("seeds", "0"),
    CarlaBackendConfig: ("servers_per_host", "0"),
    HighwayBackendConfig: ("max_vehicles", "-1"),
    CarlaConnectionConfig: ("retries", "-1"),
    RewardConfig: ("progress", "metres"),
}
# Sections that have no value a validator checks (an unknown key in them still fails by its full name).
UNVALIDATED = {FullConfig, AblateConfig, ControllerConfig}


def sections(schema: type, prefix: str = "") -> typing.Iterator[tuple[str, type]]:
    """(dotted path, dataclass type) of ``schema`` and of every dataclass nested in it, depth first."""
    yield prefix, schema
    hints = typing.get_type_hints(schema)
    for item in dataclasses.fields(schema):
        kind = hints[item.name]
        if dataclasses.is_dataclass(kind):
            yield from sections(kind, f"{prefix}{item.name}.")


def reported_key(error: BaseException) -> str:
    match = re.match(r"config key '([^']+)': ", str(error))
    assert match, f"not in the config-key style: {error}"
    return match.group(1)


CASES = [(stage, path, kind) for stage, (schema, _) in STAGES.items() for path, kind in sections(schema)]


def test_every_section_has_a_bad_value_or_is_known_to_have_no_checks():
    missing = sorted({kind.__name__ for _, _, kind in CASES if kind not in BAD_VALUE and kind not in UNVALIDATED})
    assert not missing, f"add a validated bad value for {missing} to BAD_VALUE"
    assert len(CASES) > 40  # the walk really descends into nested sections


@pytest.mark.parametrize(
    "stage, path, kind",
    [c for c in CASES if c[2] in BAD_VALUE],
    ids=lambda value: value if isinstance(value, str) else value.__name__,
)
def test_a_bad_value_is_reported_with_its_full_dotted_key(stage, path, kind):
    schema, module = STAGES[stage]
    key, value = BAD_VALUE[kind]
    with pytest.raises(ConfigError) as caught:
        load_config(schema, module.DEFAULT_CONFIG, [f"{path}{key}={value}"])
    assert reported_key(caught.value) == f"{path}{key}"
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize("stage, path", sorted({(c[0], c[1]) for c in CASES}))
def test_an_unknown_key_is_reported_with_its_full_dotted_key(stage, path):
    schema, module = STAGES[stage]
    with pytest.raises(ConfigError) as caught:
        load_config(schema, module.DEFAULT_CONFIG, [f"{path}no_such_key=1"])
    assert reported_key(caught.value) == f"{path}no_such_key"


def test_full_refuses_a_stage_copy_of_a_shared_or_wired_key():
    # full.py replaces each stage's cluster / tracking / runs folder / input path: a value set there
    # would be ignored.
    for override, key in [
        ("prep.cluster.num_cpus=4", "prep.cluster.num_cpus"),
        ("finetune.tracking.experiment=other", "finetune.tracking.experiment"),
        ("pretrain.data_dir=elsewhere", "pretrain.data_dir"),
        ("pretrain.runs_root=elsewhere", "pretrain.runs_root"),
        ("finetune.pretrain_checkpoint=other.pt", "finetune.pretrain_checkpoint"),
    ]:
        with pytest.raises(ConfigError) as caught:
            load_config(FullConfig, full.DEFAULT_CONFIG, [override])
        assert reported_key(caught.value) == key
    config = load_config(FullConfig, full.DEFAULT_CONFIG, ["cluster.num_cpus=4"])
    assert config.prep.cluster.num_cpus == config.finetune.cluster.num_cpus == 4
    config.validate()  # validating again is harmless (the wired values are the pipeline's own)


def test_full_refuses_stage_images_that_differ_from_the_vla_before_prep_drives():
    for stage in ("prep", "finetune"):
        with pytest.raises(ConfigError) as caught:
            load_config(FullConfig, full.DEFAULT_CONFIG, [f"{stage}.env.image_width=96"])
        assert reported_key(caught.value) == f"{stage}.env.image_height/width"


def test_sections_nest_and_a_message_without_a_key_gets_the_section():
    @dataclasses.dataclass
    class Leaf:
        size: int = 0

        def validate(self) -> None:
            if self.size < 1:
                raise ConfigError(f"config key 'size': must be >= 1, got {self.size}")

    with pytest.raises(ConfigError, match=r"^config key 'a\.b\.size': must be >= 1, got 0$"):
        with config_section("a."):  # a trailing dot is accepted too
            validate_section("b", Leaf())
    with pytest.raises(ConfigError, match=r"^config key 'pool': world too small$"):
        with config_section("pool"):
            raise ConfigError("world too small")
    validate_section("b", Leaf(size=1))  # a valid section passes


def test_stage_main_turns_config_and_input_errors_into_one_line_and_exit_2(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["stage.py"])

    @stage_main
    def bad_input(argv=None):
        raise StageInputError("dataset manifest /x/manifest.json is not valid JSON:\n line 1: run prep again")

    with pytest.raises(SystemExit) as exited:
        bad_input()
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err == "stage.py: input error: dataset manifest /x/manifest.json is not valid JSON: line 1: run prep again\n"

    @stage_main
    def bad_value(argv=None):
        raise ConfigError("config key 'env.suite': unknown")

    with pytest.raises(SystemExit) as exited:
        bad_value()
    assert exited.value.code == 2
    assert capsys.readouterr().err == "stage.py: config error: config key 'env.suite': unknown\n"

    @stage_main
    def bug(argv=None):
        raise KeyError("a bug")  # not a user mistake: the traceback stays

    with pytest.raises(KeyError):
        bug()
    assert error_line(ConfigError("x"), "p") == "p: config error: x"


@pytest.mark.parametrize("module", [prep, pretrain, finetune, full, sim_demo])
def test_every_stage_main_ends_an_input_error_in_one_line_and_exit_2(module, capsys, monkeypatch):
    # An input error raised inside main (here by its command-line parsing, the first thing it calls) must
    # reach the user as stage_main's one line, not as a traceback.
    def refuse(*args, **kwargs):
        raise StageInputError("checkpoint /x/vla.pt is missing:\n run pretrain first")

    parsers = [name for name in ("parse_stage_command", "parse_stage_args") if hasattr(module, name)]
    assert parsers, f"{module.__name__} parses its command line some other way: adapt this test"
    for name in parsers:
        monkeypatch.setattr(module, name, refuse)
    monkeypatch.setattr(sys, "argv", ["stage.py"])
    with pytest.raises(SystemExit) as exited:
        module.main([])
    assert exited.value.code == 2
    assert capsys.readouterr().err == "stage.py: input error: checkpoint /x/vla.pt is missing: run pretrain first\n"


def test_loaders_raise_stage_input_errors_that_name_the_file(tmp_path):
    from clear.data.shards import read_manifest
    from clear.models.checkpoint import read_checkpoint
    from clear.models.policy_checkpoint import read_policy_checkpoint

    for read in (read_checkpoint, read_policy_checkpoint):
        with pytest.raises(StageInputError, match=r"missing\.pt.*(run|path)"):
            read(tmp_path / "missing.pt")
        with pytest.raises(FileNotFoundError):  # still a FileNotFoundError for callers that catch that
            read(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(StageInputError, match=r"garbage\.pt: corrupt.*re-create it"):
        read_checkpoint(garbage)
    with pytest.raises(StageInputError, match="no dataset manifest"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(StageInputError, match=r"manifest\.json is not valid JSON"):
        read_manifest(tmp_path)


def test_a_checkpoint_whose_stored_config_does_not_build_is_an_input_error(tmp_path):
    import torch

    from clear.models.checkpoint import CHECKPOINT_FORMAT, load_checkpoint

    path = tmp_path / "old.pt"
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "config": {"preset": "tiny", "no_such_key": 1},
            "weights": "full",
            "state_dict": {},
            "tokenizer": "{}",
            "extra": {},
        },
        path,
    )
    with pytest.raises(StageInputError, match=r"old\.pt stores a model config.*no_such_key"):
        load_checkpoint(path)


# -- the command lines (each start imports torch and ray: a few seconds, so only a few) -------------------
def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "SDL_VIDEODRIVER": "dummy", "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=180, env=env)


def _assert_one_line(proc: subprocess.CompletedProcess, *needles: str) -> str:
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if ": config error: " in line or ": input error: " in line]
    assert len(lines) == 1, proc.stderr[-3000:]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def test_sim_demo_bad_value_is_one_line(tmp_path):
    line = _assert_one_line(
        _run([str(ROOT / "pipelines/sim_demo.py"), "episodes=-1"], tmp_path), "config key 'episodes'"
    )
    assert line.startswith("sim_demo.py: config error: ")


def test_finetune_missing_checkpoint_and_pretrain_missing_dataset_are_one_line(tmp_path):
    missing = tmp_path / "nowhere" / "vla.pt"
    _assert_one_line(
        _run(
            [str(ROOT / "pipelines/finetune.py"), f"pretrain_checkpoint={missing}", f"runs_root={tmp_path / 'ft'}"],
            tmp_path,
        ),
        "input error",
        str(missing),
        "pretrain stage",
    )
    _assert_one_line(
        _run([str(ROOT / "pipelines/pretrain.py"), f"data_dir={tmp_path}", f"runs_root={tmp_path / 'pt'}"], tmp_path),
        "input error",
        "manifest",
        "prep",
    )
    assert not (tmp_path / "mlflow.db").exists()  # refused before any run was recorded
    assert not (tmp_path / "ft").exists() and not (tmp_path / "pt").exists()  # and before any run folder


# -- check(): the one wording of a bound ------------------------------------------------------------------------
@dataclasses.dataclass
class _Bounded:
    size: float = 1
    other: float = 1


@dataclasses.dataclass
class _Holder:
    inner: _Bounded = dataclasses.field(default_factory=_Bounded)
    resources: dict[str, float] = dataclasses.field(default_factory=dict)

    def validate(self) -> None:
        check(self, "inner.size", ge=1)


def test_check_words_a_bound_as_config_key_must_be_got():
    with pytest.raises(ConfigError, match=r"^config key 'size': must be >= 1, got 0$"):
        check(_Bounded(size=0), "size", ge=1)
    check(_Bounded(size=1), "size", ge=1)  # in range: nothing raised


@pytest.mark.parametrize(
    ("bounds", "ok", "bad", "wording"),
    [
        ({"ge": 1}, 1, 0.5, ">= 1"),
        ({"gt": 0}, 1e-9, 0, "> 0"),
        ({"le": 1}, 1, 1.5, "<= 1"),
        ({"lt": 1}, 0.5, 1, "< 1"),
        ({"gt": 0, "le": 1}, 1, 0, "> 0 and <= 1"),
        ({"ge": 0, "lt": 1}, 0, 1, ">= 0 and < 1"),
        ({"le": 0.1}, 0.1, 0.2, "<= 0.1"),  # a fractional bound as written, a whole float as an integer
        ({"ge": 2.0}, 2, 1, ">= 2"),
    ],
)
def test_check_ge_gt_le_lt_keep_their_edges(bounds, ok, bad, wording):
    check(_Bounded(size=ok), "size", **bounds)
    with pytest.raises(ConfigError, match=rf"^config key 'size': must be {re.escape(wording)}, got {bad}$"):
        check(_Bounded(size=bad), "size", **bounds)


@pytest.mark.parametrize("value", [True, False, None, "3", float("nan")])
def test_check_rejects_a_bool_and_what_is_not_a_number(value):
    with pytest.raises(ConfigError, match=rf"^config key 'size': must be >= 0, got {re.escape(repr(value))}$"):
        check(_Bounded(size=value), "size", ge=0)


def test_check_takes_numpy_numbers_and_shows_them_plainly():
    import numpy as np

    check(_Bounded(size=np.int64(3)), "size", ge=1)
    with pytest.raises(ConfigError, match=r"^config key 'size': must be >= 1, got 0$"):
        check(_Bounded(size=np.int64(0)), "size", ge=1)


def test_check_names_the_first_bad_key_and_adds_why():
    with pytest.raises(ConfigError, match=r"^config key 'other': must be >= 1, got 0$"):
        check(_Bounded(size=1, other=0), "size", "other", ge=1)
    with pytest.raises(ConfigError, match=r"^config key 'size': must be >= -1 \(-1 = unlimited\), got -2$"):
        check(_Bounded(size=-2), "size", ge=-1, why="-1 = unlimited")
    with pytest.raises(TypeError, match="at least one bound"):
        check(_Bounded(), "size")


def test_check_walks_dotted_keys_into_sections_and_mappings():
    with pytest.raises(ConfigError, match=r"^config key 'inner\.size': must be >= 1, got 0$"):
        check(_Holder(inner=_Bounded(size=0)), "inner.size", ge=1)
    holder = _Holder(resources={"node:10.0.0.7": -1.0})  # a mapping's key keeps its own dots
    with pytest.raises(ConfigError, match=r"^config key 'resources\.node:10\.0\.0\.7': must be >= 0, got -1\.0$"):
        check(holder, "resources.node:10.0.0.7", ge=0)


def test_check_gets_its_section_prefix_through_validate_section():
    with pytest.raises(ConfigError, match=r"^config key 'env\.pool\.inner\.size': must be >= 1, got 0$"):
        with config_section("env"):
            validate_section("pool", _Holder(inner=_Bounded(size=0)))


def test_configs_bound_one_key_per_message_in_the_check_wording():
    with pytest.raises(ConfigError, match=r"^config key 'initial_seconds': must be >= 0, got -1\.0$"):
        CarlaBackendConfig(initial_seconds=-1.0).validate()
    with pytest.raises(ConfigError, match=r"^config key 'background_vehicles': must be >= 0, got -1$"):
        CarlaBackendConfig(background_vehicles=-1).validate()
    with pytest.raises(ConfigError, match=r"^config key 'carla\.connection\.port': must be > 0 and < 65536 \(a TCP"):
        validate_section("carla", CarlaBackendConfig(connection=CarlaConnectionConfig(port=70000)))
    with pytest.raises(ConfigError, match=r"^config key 'local_resources\.node:10\.0\.0\.7': must be >= 0, got -1$"):
        ClusterConfig(local_resources={"sim": 1, "learner": 1, "node:10.0.0.7": -1}).validate()
    with pytest.raises(ConfigError, match=r"^config key 'threshold': must be > 0 and <= 1, got 1\.5$"):
        PreemptionConfig(threshold=1.5).validate()


def test_a_mapping_where_a_path_belongs_is_one_line_naming_the_entry():
    # Found by test_config_properties: "policies.0.b=1" made policies["0"] a mapping, and Path() raised TypeError.
    with pytest.raises(ConfigError, match=r"^config key 'policies\.0': must be a checkpoint path, 'expert' or null"):
        load_config(EvaluateConfig, evaluate.DEFAULT_CONFIG, ["policies.0.b=1"])
    with pytest.raises(ConfigError, match=r"^config key 'finetune\.env\.carla\.route_files\.x': must be a route file"):
        load_config(FullConfig, full.DEFAULT_CONFIG, ["finetune.env.carla.route_files.x.b=1"])


def test_ray_trains_console_log_level_is_checked():
    with pytest.raises(
        ConfigError, match=r"config key 'cluster.train_log_level': must be one of DEBUG, INFO, WARNING, ERROR"
    ):
        validate_section("cluster", ClusterConfig(train_log_level="LOUD"))
