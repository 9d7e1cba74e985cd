"""The VLA's backbone and tokenizer: transformers' InternVL at toy size (``tiny``) or InternVL3-1B's weights.

``tiny`` builds the real architecture's classes and wiring from ``VLAConfig``'s tiny_* fields with random
weights; ``internvl3-1b`` loads ``OpenGVLab/InternVL3-1B-hf`` from a local dir / the local HF cache only,
and says how to fetch it when it is not there (``PretrainedWeightsNotFoundError``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from clear.models.tokenizer import (
    IMG_CONTEXT,
    load_pretrained_tokenizer,
    special_token_ids,
    train_tokenizer,
)
from clear.models.vla_config import DEFAULT_PRETRAINED, DTYPES, VLAConfig

if TYPE_CHECKING:  # no transformers import at module load
    from transformers import InternVLForConditionalGeneration


class PretrainedWeightsNotFoundError(FileNotFoundError):
    """The internvl3-1b preset's weights are not on this machine."""


# -- backbone builders ----------------------------------------------------------------------------------------
def tiny_backbone_config(config: VLAConfig, vocab_size: int, image_token_id: int):
    """The tiny InternVL architecture: the real one's classes and wiring at toy size."""
    from transformers import InternVLConfig, InternVLVisionConfig, Qwen2Config

    vision = InternVLVisionConfig(
        hidden_size=config.tiny_vision_hidden_size,
        num_hidden_layers=config.tiny_vision_layers,
        num_attention_heads=config.tiny_vision_heads,
        intermediate_size=config.tiny_vision_intermediate_size,
        image_size=config.tiny_vision_image_size,
        patch_size=config.tiny_vision_patch_size,
    )
    text = Qwen2Config(
        hidden_size=config.tiny_text_hidden_size,
        num_hidden_layers=config.tiny_text_layers,
        num_attention_heads=config.tiny_text_heads,
        num_key_value_heads=config.tiny_text_kv_heads,
        intermediate_size=config.tiny_text_intermediate_size,
        vocab_size=vocab_size,
        max_position_embeddings=config.tiny_max_positions,
        tie_word_embeddings=True,
    )
    side = config.tiny_vision_image_size // config.tiny_vision_patch_size
    return InternVLConfig(
        vision_config=vision,
        text_config=text,
        image_token_id=image_token_id,
        downsample_ratio=config.tiny_downsample_ratio,
        image_seq_length=int(side * config.tiny_downsample_ratio) ** 2,
        tie_word_embeddings=True,
    )


def internvl3_1b_backbone_config(vocab_size: int = 151674, image_token_id: int = 151667):
    """InternVL3-1B's architecture (InternViT-300M-448px + Qwen2.5-0.5B), for building on the meta device.

    The real preset loads its config from the weights' folder; this copy documents the dimensions and lets
    tests check the classes and parameter counts without allocating ~0.94B parameters.
    """
    from transformers import InternVLConfig, InternVLVisionConfig, Qwen2Config

    vision = InternVLVisionConfig(
        hidden_size=1024,
        num_hidden_layers=24,
        num_attention_heads=16,
        intermediate_size=4096,
        image_size=448,
        patch_size=14,
    )
    text = Qwen2Config(
        hidden_size=896,
        num_hidden_layers=24,
        num_attention_heads=14,
        num_key_value_heads=2,
        intermediate_size=4864,
        vocab_size=vocab_size,
        max_position_embeddings=32768,
        rope_parameters={"rope_type": "default", "rope_theta": 1_000_000.0},
        tie_word_embeddings=False,
    )
    return InternVLConfig(
        vision_config=vision,
        text_config=text,
        image_token_id=image_token_id,
        image_seq_length=256,
        downsample_ratio=0.5,
        tie_word_embeddings=False,
    )


def local_pretrained_folder(preset: str, pretrained_path: str | None) -> Path | None:
    """The folder the base weights are read from, if they are (None: the tiny preset, which has none, or a
    hub id such as ``OpenGVLab/InternVL3-1B-hf``, found in each machine's Hugging Face cache)."""
    if preset == "tiny" or pretrained_path is None:
        return None
    looks_local = (
        Path(pretrained_path).expanduser().exists()
        or pretrained_path.startswith((".", "/", "~"))
        or pretrained_path.count("/") != 1
    )
    return Path(pretrained_path).expanduser() if looks_local else None


def _resolve_pretrained(config: VLAConfig) -> str:
    source = config.pretrained_path or DEFAULT_PRETRAINED
    how = (
        f"download it on a machine with hub access (`hf download {DEFAULT_PRETRAINED} --local-dir DIR`), "
        "copy DIR here and set the VLA config key 'pretrained_path' to DIR"
    )
    folder = local_pretrained_folder(config.preset, config.pretrained_path)
    if folder is not None:
        has_weights = folder.is_dir() and (any(folder.glob("*.safetensors")) or any(folder.glob("*.bin")))
        if not (folder.is_dir() and (folder / "config.json").is_file() and has_weights):
            raise PretrainedWeightsNotFoundError(
                f"internvl3-1b weights not found at pretrained_path={str(folder)!r} (needs config.json and "
                f"*.safetensors); {how}"
            )
    return source


def build_backbone(config: VLAConfig, tokenizer) -> InternVLForConditionalGeneration:
    """``InternVLForConditionalGeneration``: random tiny, or the pretrained InternVL3-1B (local files only)."""
    from transformers import InternVLForConditionalGeneration

    ids = special_token_ids(tokenizer)
    if config.preset == "tiny":
        backbone = InternVLForConditionalGeneration(tiny_backbone_config(config, len(tokenizer), ids.image_context))
        return backbone.to(DTYPES[config.dtype])
    source = _resolve_pretrained(config)
    try:
        backbone = InternVLForConditionalGeneration.from_pretrained(
            source, local_files_only=True, dtype=DTYPES[config.dtype]
        )
    except OSError as error:
        raise PretrainedWeightsNotFoundError(
            f"cannot load internvl3-1b weights from {source!r} with local_files_only=True ({error}); "
            "set the VLA config key 'pretrained_path' to a local copy of "
            f"{DEFAULT_PRETRAINED} (`hf download {DEFAULT_PRETRAINED} --local-dir DIR`)"
        ) from None
    if backbone.config.image_token_id != ids.image_context:
        raise ValueError(
            f"tokenizer's {IMG_CONTEXT} id {ids.image_context} differs from the model's "
            f"image_token_id {backbone.config.image_token_id}: tokenizer and weights do not match"
        )
    return backbone


def build_tokenizer(config: VLAConfig, texts: Sequence[str] = (), vocab_size: int = 512):
    """tiny: a byte-level BPE trained on ``texts``; internvl3-1b: the pretrained tokenizer (local only)."""
    config.validate()
    if config.preset == "tiny":
        return train_tokenizer(texts, vocab_size)
    source = _resolve_pretrained(config)
    try:
        return load_pretrained_tokenizer(source)
    except OSError as error:
        raise PretrainedWeightsNotFoundError(
            f"cannot load the internvl3-1b tokenizer from {source!r}: {error}"
        ) from None
