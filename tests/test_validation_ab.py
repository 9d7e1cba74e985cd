"""scripts/validation_ab.py's command line: arms keep their order (the first is the reference) and a
--policy arm is checked against --seeds before any finetune or drive starts."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def validation_ab():
    spec = importlib.util.spec_from_file_location("validation_ab", ROOT / "scripts" / "validation_ab.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_arms_keep_command_line_order_across_both_flags_and_spellings(validation_ab):
    argv = ["--vla", "v.pt", "--policy", "old", "a.pt", "--var", "new", "ppo.lr=1"]
    argv += ["--variant=newer", "--policy", "ctl", "c.pt"]  # an abbreviation and the = form are arms too
    arms = validation_ab.build_parser().parse_args(argv).arms
    assert arms == [
        ("old", "policy", ["a.pt"]),
        ("new", "variant", ["ppo.lr=1"]),
        ("newer", "variant", []),
        ("ctl", "policy", ["c.pt"]),
    ]


def test_a_policy_arm_needs_one_existing_checkpoint_per_seed(validation_ab, tmp_path, capsys):
    ckpt = tmp_path / "finetuned.pt"
    ckpt.write_bytes(b"")
    with pytest.raises(SystemExit):
        validation_ab.main(["--vla", str(ckpt), "--seeds", "0", "1", "--policy", "old", str(ckpt)])
    assert "--policy old: 1 checkpoint(s) for 2 seed(s)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        validation_ab.main(["--vla", str(ckpt), "--seeds", "0", "--policy", "old", str(tmp_path / "missing.pt")])
    err = capsys.readouterr().err
    assert "--policy old: checkpoint file not found" in err and "missing.pt" in err
    with pytest.raises(SystemExit):
        validation_ab.main(["--vla", str(ckpt), "--seeds", "0"])
    assert "give at least one --variant or --policy" in capsys.readouterr().err


def test_design_holds_each_seed_and_route_minus_il_and_sizes_held_out_designs(validation_ab):
    from clear.rollout.episode_result import EpisodeResult

    def ep(route: int, ds: float, policy: str) -> EpisodeResult:
        return EpisodeResult("validation", route, None, 0, policy, {"driving_score": ds})

    il = [ep(r, 10.0 * r, "IL") for r in range(3)]
    arm = {
        0: [ep(r, 10.0 * r + 5.0, "a_s0") for r in range(3)],
        1: [ep(r, 10.0 * r + d, "a_s1") for r, d in enumerate((1, 2, 9))],
    }
    out = validation_ab.design(il, arm)
    assert out["minus_IL_by_seed_and_route"] == {
        "0": {"0": 5.0, "1": 5.0, "2": 5.0},
        "1": {"0": 1.0, "1": 2.0, "2": 9.0},
    }
    assert out["minus_IL_DS_two_level"]["mean"] == pytest.approx(27.0 / 6, abs=0.01)
    sizes = out["detectable_DS_difference_80pct_power"]
    assert sizes["10 seeds x 36 routes"] < sizes["5 seeds x 36 routes"] and set(out["variance_components"]) == {
        "seed",
        "route",
        "residual",
    }
