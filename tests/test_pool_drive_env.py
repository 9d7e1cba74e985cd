"""The simulator pool with the real driving env on a heterogeneous local cluster."""

import os
import signal

import numpy as np

from clear.envs import DriveEnvFactory, make_env_config
from clear.rollout import SimPoolConfig, SimulatorPool


def _pool():
    env_config = make_env_config(suite="bench2drive", image_width=64, image_height=32)
    config = SimPoolConfig(num_actors=2, envs_per_actor=2, num_cpus_per_actor=0.5, max_restarts=2, step_timeout_s=60)
    return SimulatorPool(config, DriveEnvFactory(env_config), simulator_resource="sim")


def test_drive_env_actors_land_on_the_sim_node_and_survive_a_kill(ray_cluster):
    with _pool() as pool:
        assert set(pool.placement()) == {ray_cluster.sim_node_id}
        obs = pool.reset(seed=3)
        assert obs[0]["image"].shape == (32, 64, 3)
        actions = pool.expert_actions()
        # Per-env trajectories keyed by episode id: a transition must extend its own episode only.
        trajectories: dict[tuple[int, int], list[float]] = {}
        last_progress: dict[int, float] = {}
        killed_pid, lost_seen = None, []
        for step in range(40):
            if step == 10:
                killed_pid = pool.pids()[0]
                os.kill(killed_pid, signal.SIGKILL)  # actor 0 dies mid-episode
            batch = pool.step(actions, with_expert=True)
            for row, env_index in enumerate(batch.env_indices):
                env_index = int(env_index)
                if batch.lost[row]:
                    lost_seen.append(env_index)
                    last_progress.pop(env_index, None)
                    continue
                key = (env_index, int(batch.prev_episode_ids[row]))
                info = batch.infos[row]
                progress = info["final_info"]["progress"] if "final_info" in info else info["progress"]
                # Progress within one episode never jumps backwards: no splice across episodes.
                if env_index in last_progress and not batch.new_episode[row]:
                    assert progress >= last_progress[env_index] - 1e-6
                trajectories.setdefault(key, []).append(progress)
                last_progress[env_index] = info["progress"]
            actions = [info["expert_action"] for info in batch.infos]
        assert sorted(lost_seen) == [0, 1]  # exactly actor 0's two envs lost their episodes
        assert {e.actor_index for e in batch.lost_episodes} <= {0}
        assert pool.pids()[0] != killed_pid  # restarted process
        assert set(pool.placement()) == {ray_cluster.sim_node_id}  # ... and still on the sim node
        # The replacement episodes got fresh ids, so nothing after the kill extends a lost episode.
        lost_ids = {(0, 0), (1, 0)}
        for (env_index, episode_id), values in trajectories.items():
            if (env_index, episode_id) in lost_ids:
                assert len(values) <= 10
        assert np.all(np.isfinite([v for values in trajectories.values() for v in values]))
