"""Models: the SimLingo-style driving VLA (transformers InternVL + peft LoRA) and the RL actor-critics.

VLA names are exported lazily: importing ``clear.models`` (or a sibling module such as an actor-critic)
does not pay for importing transformers until a VLA name is used.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "VLAConfig": "clear.models.vla_config",
    "VLAOutput": "clear.models.vla",
    "DrivingVLA": "clear.models.vla",
    "PRESETS": "clear.models.vla_config",
    "PretrainedWeightsNotFoundError": "clear.models.vla_backbone",
    "build_vla": "clear.models.vla",
    "build_backbone": "clear.models.vla_backbone",
    "build_tokenizer": "clear.models.vla_backbone",
    "configure_trainable": "clear.models.vla",
    "vla_loss": "clear.models.vla",
    "InputSpec": "clear.models.vla_inputs",
    "VLABatch": "clear.models.vla_inputs",
    "preprocess": "clear.models.vla_inputs",
    "SpecialTokenIds": "clear.models.tokenizer",
    "train_tokenizer": "clear.models.tokenizer",
    "load_pretrained_tokenizer": "clear.models.tokenizer",
    "tokenizer_to_json": "clear.models.tokenizer",
    "tokenizer_from_json": "clear.models.tokenizer",
    "apply_lora": "clear.models.lora",
    "lora_target_names": "clear.models.lora",
    "parameter_counts": "clear.models.lora",
    "CheckpointError": "clear.models.checkpoint",
    "save_checkpoint": "clear.models.checkpoint",
    "load_checkpoint": "clear.models.checkpoint",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'clear.models' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
