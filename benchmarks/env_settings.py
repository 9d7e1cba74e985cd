"""What each highway-env setting costs: env steps/s (one process, one core) under setting variants.

Prints one JSON object. Each variant changes one setting of the default training config (suite
``train``) and reports steps/s of ``env.step`` alone (the expert's planning time excluded) and the mean
number of simulated vehicles, so the default's choices can be read against their cost.

    python benchmarks/env_settings.py [--rounds 8] [--chunk 150] [--quick]
"""

from __future__ import annotations

from clear.benchmarking import bench_environment

bench_environment()

import argparse  # noqa: E402

from _env_runner import ChunkedRunner  # noqa: E402

from clear.benchmarking import emit, machine_info  # noqa: E402
from clear.envs import DriveEnv, make_env_config  # noqa: E402

DEFAULT = "default (10 Hz sim, 5 Hz policy, 128x64 camera)"
VARIANTS = {
    DEFAULT: {},
    "sim 15 Hz (3 frames/step)": {"simulation_frequency": 15},
    "sim 20 Hz (4 frames/step)": {"simulation_frequency": 20},
    "camera 256x128": {"image_width": 256, "image_height": 128, "pixels_per_metre": 4.0},
    "camera 64x32": {"image_width": 64, "image_height": 32, "pixels_per_metre": 1.0},
    "traffic x0.5": {"highway": {"traffic_density_scale": 0.5}},
    "traffic x2 (max 48 vehicles)": {"highway": {"traffic_density_scale": 2.0, "max_vehicles": 48}},
    "no traffic": {"highway": {"traffic_density_scale": 0.0}},
    "traffic window +-250 m (max 48)": {
        "highway": {"traffic_window_ahead": 250.0, "traffic_window_behind": 250.0, "max_vehicles": 48}
    },
}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=8)
    parser.add_argument("--chunk", type=int, default=150, help="steps per variant per round")
    parser.add_argument("--quick", action="store_true", help="1 round of 10 steps per variant: a smoke run")
    args = parser.parse_args(argv)
    if args.quick:
        args.rounds, args.chunk = 1, 10
    runners = {
        name: ChunkedRunner(DriveEnv(make_env_config(suite="train", **overrides)), lambda k: {"seed": k})
        for name, overrides in VARIANTS.items()
    }
    # Round-robin chunks: this machine's speed drifts by tens of percent over seconds, so variants
    # measured one after another would compare drift, not settings.
    for _ in range(args.rounds):
        for runner in runners.values():
            runner.chunk(args.chunk)
    default = runners[DEFAULT].result()["steps_per_s_median"]
    results = {}
    for name, runner in runners.items():
        row = runner.result()
        row["relative_to_default"] = row["steps_per_s_median"] / default
        results[name] = row
    result = {
        "benchmark": "env_settings",
        "machine": machine_info(),
        "setup": {
            "quick": args.quick,
            "suite": "train",
            "rounds": args.rounds,
            "chunk_steps": args.chunk,
            "measured": "steps/s inside env.step only (expert planning excluded), one process",
        },
        "variants": results,
    }
    emit(result)
    return result


if __name__ == "__main__":
    main()
