"""One DDP learner of the pretrain stage, top to bottom: validate -> (train an epoch -> validate -> log -> checkpoint).

Ray Train runs ``run_il_learner`` on every rank of the learner group (``pipelines/pretrain.py``'s worker
function wires it). Loss: smooth-L1 on path and speed waypoints + cross-entropy on the language answer
tokens (commentary and VQA), weighted by ``language_weight``. AdamW with weight decay and a cosine schedule
with warm-up. Every epoch: validation open-loop metrics (L2 at 1/2/3 s, collision rate against the logged
vehicles), a Ray Train checkpoint (so a restarted or resumed run continues from it) holding the
self-describing VLA checkpoint (``vla.pt``) and the training state, then the metrics in MLflow.

Handed in by the pipeline's worker function: ``tracker`` (rank 0's MLflow run, None on other ranks) and
``metric_buffer`` (metrics held back until the checkpoint that covers them is uploaded; ``MetricBuffer``).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from clear.cluster.learner_group import resume_state
from clear.data.shards import load_split, load_tokenizer_json, read_manifest
from clear.envs.open_loop import open_loop_metrics
from clear.il.batches import WarmupCosine, cosine_with_warmup, make_batch, rank_order
from clear.models.vla_config import VLAConfig
from clear.runs.tracking import MetricBuffer, Tracker

CHECKPOINT_FILE = "vla.pt"  # the self-describing VLA checkpoint: the stage's output
TRAIN_STATE_FILE = "train_state.pt"  # what a restarted learner resumes from: optimizer, schedule, counters


class OptimSettings(WarmupCosine, Protocol):
    lr: float
    weight_decay: float
    grad_clip: float


class PretrainSettings(Protocol):
    """What the loop reads of the stage config (``pipelines.pretrain.PretrainConfig`` is one)."""

    data_dir: str  # an absolute path on this node
    epochs: int
    batch_size: int  # per learner
    language_weight: float
    seed: int
    model: VLAConfig

    @property
    def optim(self) -> OptimSettings: ...  # read-only here: a config's own OptimConfig satisfies it


def run_il_learner(
    cfg: PretrainSettings,
    *,
    identity: str,
    dataset_hash: str,
    tracker: Tracker | None,
    metric_buffer: MetricBuffer,
) -> None:
    import ray.train
    import ray.train.torch
    import torch.distributed as dist

    from clear.models.checkpoint import save_checkpoint
    from clear.models.tokenizer import tokenizer_from_json
    from clear.models.vla import build_vla, vla_loss

    context = ray.train.get_context()
    rank, world = context.get_world_rank(), context.get_world_size()
    torch.manual_seed(cfg.seed)
    manifest = read_manifest(cfg.data_dir, dataset_hash)
    tokenizer = tokenizer_from_json(load_tokenizer_json(cfg.data_dir, manifest))
    train = load_split(cfg.data_dir, "train")  # every rank holds all: each epoch deals them out anew (rank_order)
    val = load_split(cfg.data_dir, "val")[rank::world]  # no DDP step in validation: an uneven split is fine
    horizons, dt = manifest["open_loop_horizons_s"], manifest["labels"]["speed_dt"]

    model = build_vla(cfg.model, tokenizer)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    per_rank = math.ceil(len(train) / world)  # len(rank_order(...)): the same on every rank
    steps_per_epoch = math.ceil(per_rank / cfg.batch_size)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, cosine_with_warmup(cfg.optim, cfg.epochs * steps_per_epoch)
    )
    start_epoch, global_step, pending_metrics = 0, 0, []
    state = resume_state(TRAIN_STATE_FILE, identity, "pretrain")
    if state is not None:  # resume: weights, optimizer, schedule and counters
        model.load_state_dict(state["model"], strict=False)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, global_step = state["epoch"] + 1, state["global_step"]
        torch.set_rng_state(state["rng"])
        pending_metrics = state.get("pending_metrics", [])
    ddp_model = ray.train.torch.prepare_model(model)
    device = next(model.parameters()).device
    if tracker is not None:  # where the learner group actually runs (placement by the learner tag)
        tracker.set_tag(
            "rank0_node_id",
            context.get_node_id() if hasattr(context, "get_node_id") else ray.get_runtime_context().get_node_id(),
        )
    # Metrics reach MLflow only with the checkpoint that covers them (a no-op on ranks other than 0):
    # each epoch's metrics are added to the buffer, saved inside that epoch's checkpoint as
    # "pending_metrics", and flushed once ray.train.report has uploaded it. A resumed run first replays
    # its checkpoint's pending metrics; steps MLflow already holds are skipped (see MetricBuffer).
    metric_buffer.replay(pending_metrics)

    def validate() -> dict[str, float]:
        model.eval()
        sums: dict[str, float] = {}
        with torch.no_grad():
            for k in range(0, len(val), cfg.batch_size):
                chunk = val[k : k + cfg.batch_size]
                batch = make_batch(model, tokenizer, chunk, list(range(k, k + len(chunk)))).to(device)
                output = model(batch, compute_language=True)
                losses = vla_loss(output, batch, language_weight=cfg.language_weight)
                metrics = open_loop_metrics(
                    output.speed.cpu().numpy(),
                    batch.speed_target.cpu().numpy(),
                    np.stack([s.vehicles_future for s in chunk]),
                    horizons,
                    dt,
                )
                metrics.update({f"loss_{name}": float(v) for name, v in losses.items()})
                for name, value in metrics.items():
                    sums[name] = sums.get(name, 0.0) + value * len(chunk)
        names = sorted(sums)
        totals = torch.tensor([sums[n] for n in names] + [float(len(val))], dtype=torch.float64)
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(totals)
        model.train()
        return {f"val_{n}": float(totals[i] / totals[-1].clamp_min(1.0)) for i, n in enumerate(names)}

    if start_epoch == 0:  # every rank joins validate's all-reduce; step 0 is the untrained model
        metric_buffer.add(validate(), step=0)
    for epoch in range(start_epoch, cfg.epochs):
        order = rank_order(len(train), rank, world, cfg.seed, epoch)
        running: dict[str, float] = {}
        for k in range(0, len(order), cfg.batch_size):
            idx = order[k : k + cfg.batch_size]
            batch = make_batch(model, tokenizer, [train[i] for i in idx], idx).to(device)
            losses = vla_loss(ddp_model(batch, compute_language=True), batch, language_weight=cfg.language_weight)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(trainable, cfg.optim.grad_clip)
            optimizer.step()
            scheduler.step()
            global_step += 1
            for name, value in losses.items():
                running[name] = running.get(name, 0.0) + float(value.detach()) / steps_per_epoch
        metrics = {f"train_{n}": v for n, v in running.items()} | validate()
        metrics.update(epoch=epoch + 1, lr=float(scheduler.get_last_lr()[0]), global_step=global_step)
        metric_buffer.add(metrics, step=epoch + 1)
        with tempfile.TemporaryDirectory() as folder:
            saved = None
            if rank == 0:
                save_checkpoint(
                    Path(folder) / CHECKPOINT_FILE,
                    model,
                    tokenizer,
                    extra={
                        "epoch": epoch + 1,
                        "global_step": global_step,
                        "dataset_hash": dataset_hash,
                        "val_l2_3s": metrics.get("val_l2_3s", float("nan")),
                    },
                )
                torch.save(
                    {
                        "model": {n: p.detach().cpu() for n, p in model.state_dict().items()},
                        "optimizer": optimizer.state_dict(),
                        "scheduler": scheduler.state_dict(),
                        "epoch": epoch,
                        "global_step": global_step,
                        "rng": torch.get_rng_state(),
                        "identity": identity,
                        "pending_metrics": metric_buffer.pending(),
                    },
                    Path(folder) / TRAIN_STATE_FILE,
                )
                saved = ray.train.Checkpoint.from_directory(folder)
            ray.train.report(metrics, checkpoint=saved)  # every rank reports (Ray Train V2)
        metric_buffer.flush()  # the checkpoint covering these steps is uploaded: now MLflow gets them
