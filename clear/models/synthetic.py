"""Synthetic env-shaped observations for exercising the VLA without a simulator (tests, benchmarks)."""

from __future__ import annotations

import numpy as np

from clear.envs.drive_env import COMMANDS


def synthetic_observation(rng: np.random.Generator, index: int, speed: float | None = None) -> dict:
    """A random observation in ``clear/Drive-v0``'s format (64x128 image, default prompt template)."""
    speed = float(rng.uniform(0, 30)) if speed is None else speed
    command = index % len(COMMANDS)
    return {
        "image": rng.integers(0, 256, (64, 128, 3), dtype=np.uint8),
        "speed": np.array([speed], dtype=np.float32),
        "target_points": np.array([[20.0, rng.normal() * 3], [50.0, rng.normal() * 8]], dtype=np.float32),
        "command": command,
        "speed_limit": np.array([25.0], dtype=np.float32),
        "prompt": (
            f"Current speed: {speed:.1f} m/s. Speed limit: 90 km/h. Command: {COMMANDS[command]}. "
            "What should the ego vehicle do next?"
        ),
    }


def tiny_random_vla(seed: int = 0, texts: tuple[str, ...] = ("Follow the lane.",)):
    """(model, tokenizer): the tiny VLA preset with seeded random weights, for runs that need any VLA."""
    import torch

    from clear.models.vla import build_vla
    from clear.models.vla_backbone import build_tokenizer
    from clear.models.vla_config import VLAConfig

    torch.manual_seed(seed)
    config = VLAConfig()
    tokenizer = build_tokenizer(config, list(texts))
    return build_vla(config, tokenizer), tokenizer


def save_tiny_random_vla(
    path, seed: int = 0, texts: tuple[str, ...] = ("Follow the lane.",), extra: dict | None = None
):
    """Write ``tiny_random_vla``'s checkpoint to ``path`` (finetuning works from any VLA checkpoint)."""
    from clear.models.checkpoint import save_checkpoint

    model, tokenizer = tiny_random_vla(seed, texts)
    return save_checkpoint(path, model, tokenizer, extra=extra)
