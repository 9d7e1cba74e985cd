"""The driving env as gymnasium sees it: API conformance, determinism, spaces, bad input."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import clear.envs  # noqa: F401  (registers clear/Drive-v0)
from clear.config import ConfigError
from clear.envs import COMMANDS, make_env


@pytest.mark.parametrize("suite", ["train", "longest6", "bench2drive"])
@pytest.mark.parametrize("action_space", ["waypoint", "control"])
def test_gymnasium_env_checker_passes(suite, action_space):
    env = gymnasium.make("clear/Drive-v0", suite=suite, action_space=action_space, render_mode="rgb_array")
    # The checker reports most findings (obs outside the space, wrong dtypes, non-determinism) as warnings:
    # each one fails the test. One is a design choice: the waypoint space is in metres and m/s (lateral
    # offsets +-8, a speed 0..35), not the [-1, 1] the checker recommends; the policy maps into it itself.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        if action_space == "waypoint":
            warnings.filterwarnings("ignore", message=".*symmetric and normalized space", category=UserWarning)
        check_env(env.unwrapped, skip_render_check=False)


def _expert_rollout(seed: int, steps: int = 60):
    env = make_env(suite="longest6", route_id=3)
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    info = {}
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.expert_action())
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return observations, rewards, info


def test_same_seed_gives_identical_observations_and_metrics():
    obs_a, rew_a, info_a = _expert_rollout(seed=7)
    obs_b, rew_b, info_b = _expert_rollout(seed=7)
    assert len(obs_a) == len(obs_b)
    for a, b in zip(obs_a, obs_b, strict=True):
        assert np.array_equal(a["image"], b["image"])
        assert np.array_equal(a["target_points"], b["target_points"])
        assert a["prompt"] == b["prompt"]
    assert rew_a == rew_b
    assert info_a["route_completion"] == info_b["route_completion"]


def test_different_seeds_differ():
    obs_a, _, _ = _expert_rollout(seed=1, steps=20)
    obs_b, _, _ = _expert_rollout(seed=2, steps=20)
    # strict=False: either rollout may end its episode before the other (up to 20 steps each).
    assert any(not np.array_equal(a["image"], b["image"]) for a, b in zip(obs_a, obs_b, strict=False))


def test_observation_contents():
    env = make_env(suite="bench2drive", route_id=0, image_width=96, image_height=48)  # merging: on-ramp start
    obs, info = env.reset(seed=0)
    assert obs["image"].shape == (48, 96, 3) and obs["image"].dtype == np.uint8
    assert obs["image"].std() > 0  # something is drawn
    assert obs["speed"][0] == pytest.approx(env.ego.speed)
    assert COMMANDS[obs["command"]] == "change left"  # on an on-ramp the route says merge left
    assert "Current speed" in obs["prompt"] and "change left" in obs["prompt"]
    ahead = obs["target_points"]
    assert ahead.shape == (2, 2) and np.all(ahead[:, 0] > 0)  # route targets lie ahead of the ego
    assert info["suite"] == "bench2drive" and info["ability"] == "merging"


def test_every_episode_ends_with_metrics_in_info():
    env = make_env(suite="bench2drive", route_id=20, action_space="control")
    env.reset(seed=0)
    for _ in range(2000):
        _, _, terminated, truncated, info = env.step(np.array([0.0, 1.0]))  # full throttle, straight
        if terminated or truncated:
            break
    metrics = info["episode_metrics"]
    for key in ("route_completion", "driving_score", "success", "infractions", "efficiency", "comfort", "distance"):
        assert key in metrics
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([0.0, 0.0]))


def test_unknown_suite_is_rejected_with_its_name():
    with pytest.raises(ConfigError, match="suite.*'nowhere'"):
        make_env(suite="nowhere")


def test_route_id_out_of_range_is_rejected():
    out_of_range = r"'route_id': must be >= 0 and < (\d+) \(suite 'bench2drive' has \1 routes\), got 50"
    with pytest.raises(ConfigError, match=out_of_range):
        make_env(suite="bench2drive", route_id=50)
    env = make_env(suite="bench2drive")
    with pytest.raises(ValueError, match="out of range"):
        env.reset(options={"route_id": -1})


def test_unknown_config_key_is_rejected_with_its_name():
    with pytest.raises(ConfigError, match="speed_limt"):
        make_env(speed_limt=3)
    with pytest.raises(ConfigError, match="image_width"):
        make_env(image_width="wide")


@pytest.mark.parametrize(
    "bad", [np.zeros(3), np.zeros((5, 1)), np.array([0, 0, 0, 0, np.nan]), np.array([0, 0, np.inf, 0, 10])]
)
def test_malformed_waypoint_action_is_rejected(bad):
    env = make_env(suite="bench2drive", route_id=20)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_step_before_reset_is_rejected():
    with pytest.raises(RuntimeError, match="reset"):
        make_env().step(np.zeros(5))


def test_route_suites_draw_from_disjoint_seed_streams():
    # The validation stream tunes RL and draws its learning curves: it must share no route with training
    # or with the held-out suites the final tables are driven on.
    from clear.envs.routes import SUITES, make_route, suite_seeds

    streams = {suite: set(suite_seeds(suite)) for suite in SUITES}
    for a in SUITES:
        for b in SUITES:
            if a < b:
                assert streams[a].isdisjoint(streams[b]), (a, b)
    validation, train = make_route("validation", 3), make_route("train", 3)
    assert validation.seed in streams["validation"] and validation.segments != train.segments


def test_privileged_state_matches_the_road_the_expert_drives_on():
    # The backend-neutral record language targets read (clear.envs.privileged), checked against a brute
    # force over highway-env's vehicles along an expert drive with traffic.
    from clear.envs import DriveEnv, make_env_config
    from clear.envs.language import VQA_KINDS, vqa

    env = DriveEnv(make_env_config(suite="train", route_id=2))
    env.reset(seed=2)
    seen_lead = 0
    for _ in range(80):
        state, ego = env.privileged_state(), env.ego
        lane = env.road.network.get_lane(ego.lane_index)
        others = [v for v in env.road.vehicles + env.road.objects if v is not ego]
        in_lane_ahead = [v for v in others if lane.on_lane(v.position, margin=1) and ego.lane_distance_to(v) >= 0]
        nearest = min((ego.lane_distance_to(v) - ego.LENGTH for v in in_lane_ahead), default=None)
        if state.lead_gap is None:
            assert nearest is None  # nothing ahead on the ego's own lane segment either
        else:
            seen_lead += 1  # the gap is to a real road user ahead (on the lane or its continuation)
            assert nearest is None or state.lead_gap <= nearest + 1e-6
            assert min(abs(ego.lane_distance_to(v) - ego.LENGTH - state.lead_gap) for v in others) < 0.5
        assert 1 <= state.lane <= state.lane_count and state.lane == ego.lane_index[2] + 1
        assert state.command == env.command() and COMMANDS[state.command]
        assert all(vqa(state, kind)[1] for kind in VQA_KINDS)
        _, _, terminated, truncated, _ = env.step(env.expert_action())
        if terminated or truncated:
            break
    assert seen_lead > 0  # the drive had traffic ahead, so the lead branch was checked


def test_a_process_that_rendered_the_camera_still_dies_on_sigterm():
    # SDL's video init would catch SIGTERM and never act on it: `ray stop` or Pool.terminate() then
    # waits forever on a simulator. Run in a fresh process so SDL is initialised by clear itself.
    import os
    import signal
    import subprocess
    import sys

    script = (
        "from clear.envs import make_env\n"
        "env = make_env(suite='train', route_id=0)\n"
        "env.reset(seed=0)\n"
        "print('rendered', flush=True)\n"
        "import time; time.sleep(60)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "SDL_NO_SIGNAL_HANDLERS"}
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=env, text=True)
    try:
        assert child.stdout.readline().strip() == "rendered"
        child.send_signal(signal.SIGTERM)
        assert child.wait(timeout=20) == -signal.SIGTERM
    finally:
        child.kill()
        child.wait()
