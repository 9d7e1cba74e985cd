"""What imitation learning feeds the VLA: dataset samples as the env's observations (the very format it
reads at RL time), the commentary / VQA mix of the language targets, batches, each learner's share of an
epoch and the learning-rate schedule (``clear.il.learner`` uses them).
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from clear.data.shards import Sample


class WarmupCosine(Protocol):
    """The schedule's settings (``pipelines/pretrain.py``'s ``OptimConfig``)."""

    warmup_steps: int
    min_lr_ratio: float


def sample_observation(sample: Sample) -> dict[str, Any]:
    """A dataset sample in the env's observation format (what the VLA consumes at RL time too)."""
    return {
        "image": sample.image,
        "speed": np.array([sample.speed], dtype=np.float32),
        "target_points": sample.target_points,
        "command": sample.command,
        "speed_limit": np.array([sample.speed_limit], dtype=np.float32),
        "prompt": sample.prompt,
    }


def language_pair(sample: Sample, index: int) -> tuple[str, str]:
    """(question, answer): half the samples train commentary (no question), half VQA (SimLingo's mix).

    The question is not appended to the prompt: it goes after the action queries (``vla_inputs``), so
    the waypoint queries see the same prompt at IL and RL time.
    """
    if index % 2 == 0:
        return "", sample.commentary
    return sample.question, sample.answer


def make_batch(model, tokenizer, samples: list[Sample], indices: list[int]):
    observations, questions, answers = [], [], []
    for sample, index in zip(samples, indices, strict=True):
        question, answer = language_pair(sample, index)
        observations.append(sample_observation(sample))  # the prompt stays the env's, as at RL time
        questions.append(question)
        answers.append(answer)
    return model.preprocess(
        observations,
        tokenizer,
        answers=answers,
        questions=questions,
        path_targets=np.stack([s.path for s in samples]),
        speed_targets=np.stack([s.speed_waypoints for s in samples]),
    )


def rank_order(num_samples: int, rank: int, world: int, seed: int, epoch: int) -> list[int]:
    """This rank's sample indices for one epoch, as torch's ``DistributedSampler`` (drop_last=False) picks them.

    One permutation of all samples, the same on every rank (seeded by seed and epoch), padded by wrapping
    around to a multiple of ``world`` and dealt out round-robin: every rank gets ``ceil(num_samples /
    world)`` samples, so every rank takes the same number of DDP steps (an uneven split would leave one
    rank waiting in an all-reduce forever). At most ``world - 1`` samples repeat per epoch.
    """
    order = np.random.default_rng([seed, epoch]).permutation(num_samples)
    per_rank = math.ceil(num_samples / world)
    padded = np.resize(order, per_rank * world)  # np.resize repeats the array from its start
    return [int(i) for i in padded[rank::world]]


def cosine_with_warmup(optim: WarmupCosine, total_steps: int):
    def factor(step: int) -> float:
        if step < optim.warmup_steps:
            return (step + 1) / optim.warmup_steps
        progress = min(1.0, (step - optim.warmup_steps) / max(1, total_steps - optim.warmup_steps))
        return optim.min_lr_ratio + (1 - optim.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return factor
