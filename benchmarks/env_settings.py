"""What each highway-env setting costs: env steps/s (one process, one core) under setting variants.

Prints one JSON object. Each variant changes one setting of the default training config (suite
``train``) and reports steps/s of ``env.step`` alone (the expert's planning time excluded) and the mean
number of simulated vehicles, so the default's choices can be read against their cost.

    python benchmarks/env_settings.py [--steps 1500]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from clear.envs import DriveEnv, make_env_config  # noqa: E402

VARIANTS = {
    "default (10 Hz sim, 5 Hz policy, 128x64 camera)": {},
    "sim 15 Hz (3 frames/step)": {"simulation_frequency": 15},
    "sim 20 Hz (4 frames/step)": {"simulation_frequency": 20},
    "camera 256x128": {"image_width": 256, "image_height": 128, "pixels_per_metre": 4.0},
    "camera 64x32": {"image_width": 64, "image_height": 32, "pixels_per_metre": 1.0},
    "traffic x0.5": {"traffic_density_scale": 0.5},
    "traffic x2 (max 48 vehicles)": {"traffic_density_scale": 2.0, "max_vehicles": 48},
    "traffic window +-250 m (max 48)": {"traffic_window_ahead": 250.0, "traffic_window_behind": 250.0, "max_vehicles": 48},
}


def measure(overrides: dict, steps: int, seed: int = 0) -> dict:
    env = DriveEnv(make_env_config(suite="train", **overrides))
    env.reset(seed=seed)
    stepping, vehicles, done_steps, episodes = 0.0, 0, 0, 0
    while done_steps < steps:
        action = env.expert_action()
        started = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        stepping += time.perf_counter() - started
        vehicles += len(env.road.vehicles)
        done_steps += 1
        if terminated or truncated:
            episodes += 1
            env.reset(seed=seed + episodes)
    return {"steps_per_s": done_steps / stepping, "mean_vehicles": vehicles / done_steps, "steps": done_steps,
            "episodes": episodes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    args = parser.parse_args()
    results = {name: measure(overrides, args.steps) for name, overrides in VARIANTS.items()}
    print(json.dumps({"benchmark": "env_settings", "suite": "train", "python": platform.python_version(),
                      "cpu_count": os.cpu_count(), "variants": results}, indent=2))


if __name__ == "__main__":
    main()
