"""VLA throughput on this machine's CPU: the tiny preset as the RL stage and the IL stage use it.

Prints one JSON object:
- ``rl_forward``: samples/s of the frozen VLA at batch 1, 8, 32 (eval mode, no grad, language path off),
  for the model alone on a prepared batch and end to end (``preprocess`` of env-like observations
  included, as a learner does every step);
- ``il_train``: samples/s of forward + backward + AdamW step at batch 8 (language path on, answers given);
- parameter counts of the tiny preset, and of the internvl3-1b architecture built on the meta device;
- peak RSS of this process (``resource.getrusage``), and the 1-minute load average around the run:
  with other jobs on the two cores, 2 torch threads can be several times slower than 1 (``--threads 1``).
Each number is the median of ``--rounds`` timed rounds after a warm-up.

    python benchmarks/vla_throughput.py [--rounds 5] [--threads N] [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import time

import numpy as np
import torch

from clear.benchmarking import emit, machine_info
from clear.models.lora import parameter_counts
from clear.models.synthetic import synthetic_observation
from clear.models.tokenizer import train_tokenizer
from clear.models.vla import build_vla, vla_loss
from clear.models.vla_backbone import internvl3_1b_backbone_config
from clear.models.vla_config import VLAConfig

ANSWERS = [
    "Keep the lane and hold speed.",
    "Slow down, the car ahead brakes.",
    "Change to the left lane.",
    "Take the exit ahead.",
]


def observation(rng: np.random.Generator, index: int) -> dict:
    return synthetic_observation(rng, index)


MIN_SECONDS = 0.5  # per timed round (--quick: 0.1)


def rate(fn, samples: int, rounds: int, min_seconds: float | None = None) -> float:
    """Median samples/s over ``rounds`` rounds, each repeating ``fn`` for at least ``min_seconds``."""
    min_seconds = MIN_SECONDS if min_seconds is None else min_seconds
    fn()  # warm-up
    rates = []
    for _ in range(rounds):
        calls, start = 0, time.perf_counter()
        while True:
            fn()
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds:
                break
        rates.append(calls * samples / elapsed)
    return round(statistics.median(rates), 1)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="1 round of 0.1 s per figure: a smoke run")
    args = parser.parse_args(argv)
    global MIN_SECONDS
    if args.quick:
        args.rounds, MIN_SECONDS = 1, 0.1
    if args.threads:
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()[0]
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    texts = [observation(rng, i)["prompt"] for i in range(256)] + ANSWERS
    tokenizer = train_tokenizer(texts, vocab_size=512)
    config = VLAConfig()
    model = build_vla(config, tokenizer)
    observations = [observation(rng, i) for i in range(32)]

    model.eval()
    rl_forward: dict[str, dict[str, float]] = {}
    for batch_size in (1, 8, 32):
        obs = observations[:batch_size]
        batch = model.preprocess(obs, tokenizer)

        def forward(batch=batch):
            with torch.no_grad():
                model(batch, compute_language=False)

        rl_forward[f"batch_{batch_size}"] = {
            "model_samples_per_s": rate(forward, batch_size, args.rounds),
            "with_preprocess_samples_per_s": rate(lambda obs=obs: model.plan(obs, tokenizer), batch_size, args.rounds),
            "sequence_length": int(batch.input_ids.shape[1]),
        }

    model.train()
    il_obs = observations[:8]
    x = np.arange(1, 21, dtype=np.float32)
    path = np.stack([np.stack([x, np.zeros_like(x)], -1)] * 8)
    speed = np.stack([np.stack([0.25 * np.arange(1, 13, dtype=np.float32) * 10, np.zeros(12, np.float32)], -1)] * 8)
    answers = [ANSWERS[i % len(ANSWERS)] for i in range(8)]
    il_batch = model.preprocess(il_obs, tokenizer, answers=answers, path_targets=path, speed_targets=speed)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-5, weight_decay=0.1)

    def train_step():
        loss = vla_loss(model(il_batch), il_batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    il_rate = rate(train_step, 8, args.rounds)

    with torch.device("meta"):
        from transformers import InternVLForConditionalGeneration

        big = build_vla(
            VLAConfig(preset="internvl3-1b"),
            tokenizer,
            backbone=InternVLForConditionalGeneration(internvl3_1b_backbone_config()),
        )
    big_counts = parameter_counts(big)

    result = {
        "benchmark": "vla_throughput",
        "machine": machine_info(),
        "setup": {"quick": args.quick, "rounds": args.rounds, "seconds_per_round": MIN_SECONDS},
        "preset": "tiny",
        "device": "cpu",
        "torch_threads": torch.get_num_threads(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "cpu_arch": platform.machine(),
        "tiny_dims": {
            "tiles": config.num_tiles,
            "tile_px": model.spec.tile_size,
            "tokens_per_tile": model.spec.tokens_per_tile,
            "vision_hidden": config.tiny_vision_hidden_size,
            "vision_layers": config.tiny_vision_layers,
            "text_hidden": config.tiny_text_hidden_size,
            "text_layers": config.tiny_text_layers,
            "vocab": len(tokenizer),
        },
        "rl_forward": rl_forward,
        "il_train_batch_8": {"samples_per_s": il_rate, "sequence_length": int(il_batch.input_ids.shape[1])},
        "parameters_tiny": parameter_counts(model),
        "parameters_internvl3_1b_meta": {key: big_counts[key] for key in ("total", "trainable", "trainable_lora")},
        "load_average_1m": {
            "before": round(load_before, 2),
            "after": round(os.getloadavg()[0], 2),
            "cpus": os.cpu_count(),
        },  # other jobs on the cores skew every rate
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    emit(result)
    return result


if __name__ == "__main__":
    main()
