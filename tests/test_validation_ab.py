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
