"""Benchmarks say what they measure: the shared helper, the ideal-rate formula, rl_throughput's replay
baseline (same work as the policy), scale_sim's latency profile, and quick runs of the cheap benchmarks
(each prints exactly one JSON object stating its setup)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clear.benchmarking import emit, ideal_rate, machine_info

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
PYTHON = sys.executable


@pytest.fixture(scope="module", autouse=True)
def _benchmarks_importable():
    sys.path.insert(0, str(BENCH))  # benchmarks are scripts; their helpers are siblings on the path
    yield
    sys.path.remove(str(BENCH))


def _run_json(script: str, *args: str, timeout: int = 120) -> dict:
    done = subprocess.run(
        [PYTHON, str(BENCH / script), *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout)  # the whole stdout is one JSON object


def test_machine_info_and_json_stdout_keep_stdout_to_one_object():
    info = machine_info()
    assert info["cpu_count"] >= 1 and info["usable_cores"] >= 1 and info["versions"]["numpy"]
    code = (
        "from clear.benchmarking import emit, json_stdout\n"
        "import os\n"
        "with json_stdout():\n"
        "    print('library chatter')\n"
        "    os.write(1, b'raylet chatter\\n')\n"
        "    emit({'benchmark': 'x', 'value': 1})\n"
    )
    done = subprocess.run([PYTHON, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    result = json.loads(done.stdout)
    assert result["value"] == 1 and "machine" in result
    assert "library chatter" in done.stderr and "raylet chatter" in done.stderr
    assert "chatter" not in done.stdout


def test_emit_adds_machine_info_once_and_writes_numpy_and_paths_as_plain_json(capsys, tmp_path):
    emit({"benchmark": "x", "rate": np.float32(2.5), "counts": np.arange(3), "out": tmp_path})
    result = json.loads(capsys.readouterr().out)
    assert result["rate"] == 2.5 and result["counts"] == [0, 1, 2] and result["out"] == str(tmp_path)
    assert result["machine"]["cpu_count"] >= 1 and result["machine"]["versions"]["numpy"] == np.__version__
    emit({"benchmark": "y", "machine": {"measured_on": "another"}})  # a result that brings its own is kept
    assert json.loads(capsys.readouterr().out)["machine"] == {"measured_on": "another"}


def test_ideal_rate_is_cores_over_the_core_seconds_of_one_sample():
    assert ideal_rate(2, 0.003, 0.005, 0.0002) == pytest.approx(2 / 0.0082)
    assert ideal_rate(4, 0.001, 0.0, 0.0) == pytest.approx(4000.0)
    with pytest.raises(ValueError):
        ideal_rate(0, 0.001, 0.001, 0.001)
    with pytest.raises(ValueError):
        ideal_rate(2, 0.0, 0.0, 0.0)


def test_rl_throughput_raw_baseline_replays_the_policy_on_the_same_episodes(tmp_path):
    import _rl_replay
    import rl_throughput

    from clear.models.synthetic import save_tiny_random_vla

    checkpoint = save_tiny_random_vla(tmp_path / "vla.pt")
    config = _rl_replay.stage_config(checkpoint, 1, 192, tmp_path, rl_throughput.QUICK_PPO)
    policy, agent = _rl_replay.build_policy(config)
    trace = _rl_replay.record_trace(config, policy, 48)
    envs = config.simulators.num_actors * config.simulators.envs_per_actor
    assert trace["commands"].shape == (envs, 48, 5) and len(trace["batch"]) == envs * 48
    raw = _rl_replay.replay(config, trace)
    # The same envs, seeds and actions: the same number of steps and the same resets as the trace.
    assert raw["steps"] == envs * 48 and raw["resets"] == trace["resets"]
    assert raw["steps_per_s"] > 0 and raw["env_core_s_per_step"] > 0
    vla = _rl_replay.vla_core_s_per_sample(policy, trace["observations"], envs // config.rollout_groups, 0.1)
    ppo, _ = _rl_replay.ppo_core_s_per_sample(agent, trace["batch"], config.ppo, 1)
    assert vla > 0 and ppo > 0
    assert ideal_rate(2, raw["env_core_s_per_step"], vla, ppo) < 2 / raw["env_core_s_per_step"]


def test_scale_sim_carla_profile_has_the_stated_mean_and_tail():
    import _scale_sim_env as scale_sim_env
    import scale_sim

    rng = np.random.default_rng(0)
    latency = scale_sim_env.Latency("carla:300")
    samples = np.array([latency.sample(rng) for _ in range(20000)])
    assert samples.mean() == pytest.approx(0.300, rel=0.05)
    assert np.mean(samples == scale_sim_env.STALL_S) == pytest.approx(0.01, abs=0.003)
    assert scale_sim_env.Latency("constant:50").sample(rng) == 0.05
    with pytest.raises(ValueError):
        scale_sim_env.Latency("gauss:3")
    # The target a run is judged by: CARLA-like latency needs busy simulators and the ideal rate, fast
    # steps (<= 50 ms) the rate alone; slower constant steps have no target (None).
    carla, fast, slow = (argparse.Namespace(latency=spec) for spec in ("carla:300", "constant:20", "constant:80"))
    assert scale_sim._meets(carla, 0.95, 0.95) is True and scale_sim._meets(carla, 0.94, 1.0) is False
    assert scale_sim._meets(fast, 0.0, 0.9) is True and scale_sim._meets(fast, 1.0, 0.89) is False
    assert scale_sim._meets(slow, 1.0, 1.0) is None

    env = scale_sim_env.LatencyEnv(0, scale_sim_env.OBS_SHAPES["paper"], scale_sim_env.Latency("constant:0"))
    obs, _ = env.reset(seed=0)
    assert obs["image"].dtype == np.uint8 and obs["image"].nbytes == 2 * 448 * 448 * 3
    ended = 0
    for _ in range(130):
        _, _, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
        if terminated or truncated:
            ended += 1
            env.reset()
    assert ended >= 2  # episodes end and reset within a measurement


@pytest.mark.parametrize(
    "script, keys",
    [
        ("env_settings.py", {"variants"}),
        ("expert_suites.py", {"suites"}),
        ("vla_throughput.py", {"rl_forward", "il_train_batch_8"}),
    ],
)
def test_cheap_benchmark_quick_mode_prints_one_json_with_its_setup(script, keys):
    result = _run_json(script, "--quick")
    assert {"benchmark", "machine", "setup"} | keys <= set(result)
    assert result["setup"]["quick"] is True


def test_env_speed_quick_drives_bit_identical_episodes_on_both_engines():
    result = _run_json("env_speed.py", "--quick")
    assert result["setup"]["quick"] is True and {"speedup_train", "speedup_longest6"} <= set(result)
    for suite in ("train", "longest6"):
        row = result["suites"][suite]
        assert row["plain"]["steps"] == row["fast"]["steps"] == 10, suite
        assert row["identical"] is True and row["plain"]["digest"] == row["fast"]["digest"], suite
    assert result["identical"] is True


def test_eval_throughput_quick_times_both_paths_on_the_same_jobs():
    result = _run_json("eval_throughput.py", "--quick", "--backend", "local")
    assert result["setup"]["quick"] is True and result["setup"]["backend"] == "local"
    assert result["setup"]["route_limits"] == "short"  # the smoke run: a random IL under LB2.0 may stand 180 s
    assert result["setup"]["suites"] == ["bench2drive"]  # longest6's ~1000-step episodes only at full size
    for path in ("old", "new"):
        for row in ("IL", "expert"):
            cell = result["paths"][path][row]["bench2drive"]
            assert cell["episodes"] == 1 and cell["env_steps"] > 0 and cell["seconds"] > 0, (path, row)
    old_expert, new_expert = (result["paths"][p]["expert"]["bench2drive"] for p in ("old", "new"))
    assert old_expert["env_steps"] == new_expert["env_steps"]  # the expert drives the same episode without a camera
    assert result["identical"] == (result["episodes_differing"] == 0) and result["episodes_differing"] <= 1  # IL's
    assert result["speedup"] > 0 and result["full_suite_minutes"] is None  # no extrapolation from one suite


def test_scale_sim_quick_runs_through_the_pool_with_resets():
    result = _run_json("scale_sim.py", "--quick", "--obs", "tiny", timeout=240)
    assert sorted(result["runs"]) == ["4_tiny_completion", "4_tiny_sync"]  # both modes, one run
    for mode in ("sync", "completion"):
        run = result["runs"][f"4_tiny_{mode}"]
        assert run["setup"]["collection_mode"] == mode
        assert run["setup"]["obs_shape_uint8"] == [64, 128, 3] and result["setup"]["latency"]["kind"] == "constant"
        assert 0 < run["rollout_over_ideal"] <= 1.05 and run["ideal_steps_per_s"] > 0
        assert 0 < run["sim_utilization_incl_update"] <= run["sim_utilization_rollout"] <= 1.0
        assert run["meets_target"] == (run["rollout_over_ideal"] >= 0.9)  # 20 ms steps: the 0.9-of-ideal target


@pytest.mark.slow
def test_scale_sim_runs_a_two_learner_ddp_group():
    # The DD-PPO path (Ray Train, 2 gloo learners, partial batches all-reduced) that --quick skips: a
    # full-size run once failed here only, after the quick test had passed.
    result = _run_json(
        "scale_sim.py",
        *("--actors", "4", "--learners", "2", "--obs", "tiny", "--latency", "constant:20"),
        *("--steps", "16", "--rollouts", "1", "--modes", "completion", "--envs-per-actor", "2"),
        timeout=300,
    )
    run = result["runs"]["4_tiny_completion"]
    assert run["setup"]["simulators"] == 8
    assert result["setup"]["learners"] == 2
    assert 0 < run["rollout_over_ideal"] <= 1.05 and run["ideal_steps_per_s"] > 0


def test_bootstrap_coverage_scores_three_intervals_on_the_same_trials():
    result = _run_json("bootstrap_coverage.py", "--trials", "12", "--replicates", "200", "--routes", "8")
    assert result["trials"] == 12 and set(result["coverage"]) == {"crossed", "rliable_stratified", "routes_only"}
    assert all(0.0 <= c <= 1.0 for c in result["coverage"].values())
    # With a seed effect the crossed interval is the widest: it is the only one that resamples it.
    widths = result["mean_width"]
    assert widths["crossed"] > widths["rliable_stratified"] and widths["crossed"] > widths["routes_only"]
