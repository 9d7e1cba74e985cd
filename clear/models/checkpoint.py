"""VLA checkpoints that rebuild their model from the config stored inside them (nanoGPT style).

One ``torch.save`` file, written atomically (temp file in the target folder + ``os.replace``), holding
only plain containers, strings, numbers and tensors so that ``torch.load(weights_only=True)`` reads it:

    {"format": "clear-vla/1", "config": VLAConfig as a dict, "weights": "full" | "trainable",
     "state_dict": {...}, "tokenizer": tokenizer JSON, "extra": caller's dict (step, optimizer, ...)}

tiny: ``weights="full"`` (the random base weights are part of the model). internvl3-1b: only the
trainable tensors (LoRA, heads, nav MLP, queries, and InternViT / projector when trained); the frozen
base comes from ``config["pretrained_path"]`` again at load time.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from clear.atomic import atomic_output
from clear.config import ConfigError, StageInputError, to_dict
from clear.models.tokenizer import tokenizer_from_json, tokenizer_to_json
from clear.models.vla import DrivingVLA, build_vla
from clear.models.vla_config import VLAConfig

CHECKPOINT_FORMAT = "clear-vla/1"
_PLAIN = (str, int, float, bool, type(None), torch.Tensor)


class CheckpointError(StageInputError, RuntimeError):
    """A checkpoint file is missing, corrupt or of another kind; the message names the file and what to do.

    A ``StageInputError``, so a stage's command line prints it as one line (exit status 2).
    """


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The checkpoint file does not exist."""


# Which stage writes each kind of checkpoint (for the "what to do" half of an error message).
_WRITTEN_BY = {
    "VLA": "the pretrain stage (runs/pretrain/latest/vla.pt)",
    "policy": "the finetune stage (runs/finetune/latest/finetuned.pt)",
}


def _remedy(what: str) -> str:
    return f"point to a {what} checkpoint written by {_WRITTEN_BY.get(what, 'its stage')}"


def _check_plain(value: Any, where: str) -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, (str, int)):
                raise TypeError(f"checkpoint {where}: key {key!r} is not a str/int")
            _check_plain(item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            _check_plain(item, f"{where}[{index}]")
    elif not isinstance(value, _PLAIN):
        raise TypeError(
            f"checkpoint {where} is a {type(value).__name__}; only dicts, lists, str, numbers, "
            "bools, None and tensors load with torch.load(weights_only=True)"
        )


def checkpoint_state_dict(model: DrivingVLA) -> tuple[str, dict[str, torch.Tensor]]:
    """(weights kind, tensors): everything for tiny, the trainable tensors for a pretrained backbone."""
    if model.config.preset == "tiny":
        return "full", {key: value.detach().cpu() for key, value in model.state_dict().items()}
    trainable = {name for name, parameter in model.named_parameters() if parameter.requires_grad}
    return "trainable", {key: value.detach().cpu() for key, value in model.state_dict().items() if key in trainable}


def save_checkpoint(path: str | Path, model: DrivingVLA, tokenizer, extra: dict | None = None) -> Path:
    """Write the checkpoint atomically; ``extra`` must be weights_only-loadable (checked here)."""
    path = Path(path)
    extra = dict(extra or {})
    _check_plain(extra, "extra")
    weights, state_dict = checkpoint_state_dict(model)
    payload = {
        "format": CHECKPOINT_FORMAT,
        "config": to_dict(model.config),
        "weights": weights,
        "state_dict": state_dict,
        "tokenizer": tokenizer_to_json(tokenizer),
        "extra": extra,
    }
    with atomic_output(path) as tmp, open(tmp, "wb") as handle:
        torch.save(payload, handle)
        handle.flush()
        os.fsync(handle.fileno())
    return path


def load_payload(path: str | Path, expected_format: str, what: str) -> dict[str, Any]:
    """A checkpoint file's dict (``weights_only=True``) of ``expected_format``; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFoundError(
            f"{what} checkpoint not found: {path}: check the path, or run "
            f"{_WRITTEN_BY.get(what, 'the stage that writes it')} first"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, ValueError, OSError) as error:
        detail = (str(error).splitlines() or [""])[0].split(". ")[0][:160]  # torch's advice after it misleads
        raise CheckpointError(
            f"cannot read {what} checkpoint {path}: corrupt or not a torch checkpoint "
            f"({type(error).__name__}: {detail}); re-create it, or {_remedy(what)}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(
            f"{path} is not a {what} checkpoint (format {found!r}, expected {expected_format!r}); {_remedy(what)}"
        )
    return payload


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict (``weights_only=True``), with clear errors naming the file."""
    payload = load_payload(path, CHECKPOINT_FORMAT, "VLA")
    check_vla_payload(payload, str(path))
    return payload


def check_vla_payload(payload: Any, source: str) -> None:
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{source} is not a VLA checkpoint payload (expected {CHECKPOINT_FORMAT!r})")
    missing = [key for key in ("config", "weights", "state_dict", "tokenizer", "extra") if key not in payload]
    if missing:
        raise CheckpointError(f"VLA checkpoint {source} lacks {missing}")


def load_checkpoint(
    path: str | Path, pretrained_path: str | None = None, map_location: str | torch.device = "cpu"
) -> tuple[DrivingVLA, Any, dict]:
    """(model, tokenizer, extra), the model rebuilt from the stored config and put in eval mode.

    ``pretrained_path`` overrides the stored one (the base weights live elsewhere on this machine).
    """
    return model_from_payload(read_checkpoint(path), str(path), pretrained_path, map_location)


def model_from_payload(
    payload: dict[str, Any], source: str, pretrained_path: str | None = None, map_location: str | torch.device = "cpu"
) -> tuple[DrivingVLA, Any, dict]:
    """``load_checkpoint`` for a payload already read (e.g. the VLA inside a policy checkpoint).

    ``source`` names where the payload came from, for error messages.
    """
    check_vla_payload(payload, source)
    path = source
    values = dict(payload["config"])
    if pretrained_path is not None:
        values["pretrained_path"] = pretrained_path
    try:
        config = VLAConfig.from_dict(values)
    except ConfigError as error:
        raise CheckpointError(
            f"VLA checkpoint {path} stores a model config this code cannot build ({error}); "
            f"re-create it with the pretrain stage of this version"
        ) from None
    try:
        tokenizer = tokenizer_from_json(payload["tokenizer"])
    except ValueError as error:
        raise CheckpointError(f"VLA checkpoint {path}: {error}") from None
    model = build_vla(config, tokenizer)
    strict = payload["weights"] == "full"
    result = model.load_state_dict(payload["state_dict"], strict=False)
    trainable = {name for name, parameter in model.named_parameters() if parameter.requires_grad}
    absent = set(result.missing_keys) if strict else set(result.missing_keys) & trainable
    if result.unexpected_keys or absent:
        raise CheckpointError(
            f"VLA checkpoint {path} does not match the model its config builds: "
            f"missing {sorted(absent)[:5]}, unexpected {sorted(result.unexpected_keys)[:5]}"
        )
    return model.to(map_location).eval(), tokenizer, payload["extra"]
