"""SimLingo-style driving VLA on transformers' InternVL (InternViT + pixel shuffle + projector + Qwen2).

    e_I = f_vis(tiles)   e_nav = f_nav(n_t)   e_l = f_tok(l_t)
    [h_t, O_p, O_w] = F_theta(TI(e_I, e_nav, e_l), q_p, q_w)
    P_hat = cumsum(psi_p(O_p))  (B, N_p, 2)      W_hat = cumsum(psi_w(O_w))  (B, N_w, 2)

The backbone is ``InternVLForConditionalGeneration`` (its ``.model`` is ``InternVLModel``; its
``lm_head`` is the language path). ``tiny`` builds it from the config fields below with random weights;
``internvl3-1b`` loads ``OpenGVLab/InternVL3-1B-hf`` from a local dir / the local HF cache only.
h_t, the driving feature the RL stage consumes, is the mean of the 2Q action-query outputs (B, hidden).
The token layout is documented in ``vla_inputs.py``; LoRA and the trainable set in ``lora.py`` and
``configure_trainable``; checkpoints in ``checkpoint.py``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import nn

from clear.config import ConfigError, check
from clear.models.lora import apply_lora, is_lora_parameter
from clear.models.tokenizer import (
    IMG_CONTEXT,
    SpecialTokenIds,
    load_pretrained_tokenizer,
    special_token_ids,
    train_tokenizer,
)
from clear.models.vla_inputs import IGNORE_INDEX, InputSpec, VLABatch, preprocess

if TYPE_CHECKING:  # no transformers import at module load
    from transformers import InternVLForConditionalGeneration, PreTrainedConfig

PRESETS = ("tiny", "internvl3-1b")
DEFAULT_PRETRAINED = "OpenGVLab/InternVL3-1B-hf"
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
# VLAConfig key -> the dataset's LabelConfig key it must equal (``VLAConfig.check_labels``)
LABEL_KEYS = {
    "num_path_waypoints": "num_path",
    "path_waypoint_spacing": "path_spacing",
    "num_speed_waypoints": "num_speed",
    "speed_waypoint_dt": "speed_dt",
}


@dataclass
class VLAConfig:
    """The VLA's architecture and adaptation settings (stored in every checkpoint)."""

    preset: str = "tiny"  # tiny (random InternVL built from the tiny_* fields) | internvl3-1b (pretrained)
    # internvl3-1b: local model dir; None -> OpenGVLab/InternVL3-1B-hf in the local HF cache
    pretrained_path: str | None = None
    dtype: str = "float32"  # backbone weights: float32 | bfloat16 | float16 (heads, nav MLP, queries stay float32)
    image_height: int = 64  # camera image height [px] (DriveEnvConfig.image_height)
    image_width: int = 128  # camera image width [px]; split into num_tiles tiles side by side
    num_tiles: int = 2  # image tiles per camera image (SimLingo: 2)
    # What the heads predict: the dataset's label settings (pretrain refuses a dataset labelled otherwise,
    # ``check_labels``), stored in every checkpoint so RL reads the spacing from the model it acts on.
    num_path_waypoints: int = 20  # N_p geometric path waypoints (dataset labels.num_path) ...
    path_waypoint_spacing: float = 1.0  # ... this many metres apart (labels.path_spacing)
    num_speed_waypoints: int = 12  # N_w temporal speed waypoints (labels.num_speed) ...
    speed_waypoint_dt: float = 0.25  # ... this many seconds apart (labels.speed_dt)
    nav_dim: int = 10  # 2 x target points (2 -> 4) + command one-hot (4) + speed (1) + speed limit (1)
    num_nav_tokens: int = 1  # LLM token slots the nav MLP fills
    num_query_tokens: int = 1  # tokens per action query (q_p and q_w each); their outputs are flattened into the head
    max_prompt_tokens: int = 64  # prompt tokens kept (truncated beyond)
    max_answer_tokens: int = 32  # answer tokens kept (IL language supervision)
    head_hidden_size: int = 256  # hidden width of psi_p, psi_w and the nav MLP
    position_scale: float = 50.0  # target points are divided by this before the nav MLP [m]
    speed_scale: float = 30.0  # speed and speed limit are divided by this before the nav MLP [m/s]
    lora_r: int = 32  # LoRA rank on the LLM (SimLingo / CLEAR); 0 disables LoRA
    lora_alpha: int = 64  # LoRA alpha
    lora_dropout: float = 0.1  # LoRA dropout
    # "all-linear" (every Linear in the LLM) or leaf names like [q_proj, v_proj]
    lora_targets: str | list[str] = "all-linear"
    freeze_vision: bool = True  # keep InternViT frozen (False: train it fully)
    train_projector: bool = False  # train the pixel-shuffle projector (mlp1) too
    tiny_vision_image_size: int = 64  # tiny: InternViT input tile size [px]
    tiny_vision_patch_size: int = 8  # tiny: patch size [px] -> (64 / 8)^2 = 64 patches per tile
    tiny_vision_hidden_size: int = 64  # tiny: InternViT width
    tiny_vision_layers: int = 2  # tiny: InternViT depth
    tiny_vision_heads: int = 4  # tiny: InternViT attention heads
    tiny_vision_intermediate_size: int = 256  # tiny: InternViT MLP width
    tiny_downsample_ratio: float = 0.5  # tiny: pixel-shuffle ratio (64 patches -> 16 tokens per tile)
    tiny_text_hidden_size: int = 128  # tiny: Qwen2 width (= h_t size)
    tiny_text_layers: int = 2  # tiny: Qwen2 depth
    tiny_text_heads: int = 4  # tiny: Qwen2 attention heads
    tiny_text_kv_heads: int = 2  # tiny: Qwen2 key/value heads (GQA)
    tiny_text_intermediate_size: int = 384  # tiny: Qwen2 MLP width
    tiny_max_positions: int = 512  # tiny: Qwen2 max sequence length

    def validate(self) -> None:
        def fail(key: str, message: str) -> None:
            raise ConfigError(f"config key '{key}': {message}")

        if self.preset not in PRESETS:
            fail("preset", f"must be one of {', '.join(PRESETS)}, got {self.preset!r}")
        if self.dtype not in DTYPES:
            fail("dtype", f"must be one of {', '.join(DTYPES)}, got {self.dtype!r}")
        check(
            self,
            "image_height",
            "image_width",
            "num_tiles",
            "num_path_waypoints",
            "num_speed_waypoints",
            "num_nav_tokens",
            "num_query_tokens",
            "max_prompt_tokens",
            "max_answer_tokens",
            "head_hidden_size",
            "lora_alpha",
            "tiny_vision_image_size",
            "tiny_vision_patch_size",
            "tiny_vision_hidden_size",
            "tiny_vision_layers",
            "tiny_vision_heads",
            "tiny_vision_intermediate_size",
            "tiny_text_hidden_size",
            "tiny_text_layers",
            "tiny_text_heads",
            "tiny_text_kv_heads",
            "tiny_text_intermediate_size",
            "tiny_max_positions",
            ge=1,
        )
        if self.image_width % self.num_tiles:
            fail("num_tiles", f"must split image_width={self.image_width} into equal tiles, got {self.num_tiles}")
        if self.nav_dim < 8 or (self.nav_dim - 6) % 2:
            fail("nav_dim", f"must be 2 x (target points) + 4 (command) + 2 (speed, speed limit), got {self.nav_dim}")
        check(self, "path_waypoint_spacing", "speed_waypoint_dt", "position_scale", "speed_scale", gt=0)
        check(self, "lora_r", ge=0, why="0 disables LoRA")
        check(self, "lora_dropout", ge=0, lt=1)
        if not self.lora_targets:
            fail("lora_targets", f"must be 'all-linear' or a list of Linear layer names, got {self.lora_targets!r}")
        if self.preset == "tiny":
            patches = self.tiny_vision_image_size / self.tiny_vision_patch_size
            side = patches * self.tiny_downsample_ratio
            if patches != int(patches) or side != int(side) or side < 1 or (1 / self.tiny_downsample_ratio) % 1:
                fail(
                    "tiny_downsample_ratio",
                    f"must turn {self.tiny_vision_image_size} px / patch {self.tiny_vision_patch_size} into a whole "
                    f"number of tokens per side, got {self.tiny_downsample_ratio}",
                )
            if self.tiny_vision_hidden_size % self.tiny_vision_heads:
                fail(
                    "tiny_vision_heads",
                    f"must divide tiny_vision_hidden_size={self.tiny_vision_hidden_size}, got {self.tiny_vision_heads}",
                )
            if self.tiny_text_hidden_size % self.tiny_text_heads or self.tiny_text_heads % self.tiny_text_kv_heads:
                fail(
                    "tiny_text_heads",
                    f"must divide tiny_text_hidden_size={self.tiny_text_hidden_size} and be a multiple of "
                    f"tiny_text_kv_heads={self.tiny_text_kv_heads}, got {self.tiny_text_heads}",
                )

    def check_labels(self, labels: Mapping[str, Any], source: str) -> None:
        """The heads predict the waypoints ``labels`` (a dataset manifest's) describe, or a ConfigError.

        Keys are named relative to this config (the stage adds ``model.``).
        """
        for key, label_key in LABEL_KEYS.items():
            if label_key not in labels:
                raise ConfigError(
                    f"config key '{key}': the dataset {source} does not record labels.{label_key}; re-run prep"
                )
            mine, theirs = getattr(self, key), labels[label_key]
            if abs(float(mine) - float(theirs)) > 1e-9:
                raise ConfigError(
                    f"config key '{key}': {mine} differs from the dataset's labels.{label_key} = "
                    f"{theirs} ({source}); set {key}={theirs} or re-run prep with "
                    f"labels.{label_key}={mine}"
                )

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> VLAConfig:
        """A validated config from a plain dict (a checkpoint's), failing on unknown keys by name."""
        from omegaconf import OmegaConf
        from omegaconf.errors import OmegaConfBaseException

        from clear.config import describe_config_error

        try:
            config = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), dict(values)))
        except OmegaConfBaseException as error:
            raise ConfigError(describe_config_error(error)) from None
        assert isinstance(config, cls)  # to_object of a structured config is an instance of its dataclass
        config.validate()
        return config


@dataclass
class VLAOutput:
    """What one VLA forward returns."""

    h: torch.Tensor  # (B, hidden) driving feature h_t (mean of the action-query outputs), float32
    path: torch.Tensor  # (B, N_p, 2) P_hat, ego frame [m], float32
    speed: torch.Tensor  # (B, N_w, 2) W_hat, ego frame [m], float32
    lm_logits: torch.Tensor | None = None  # (B, L, vocab) language-path logits; None with compute_language=False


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


def mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, hidden), nn.GELU(), nn.Linear(hidden, outputs))


def _sub_config(config: dict[Any, Any] | PreTrainedConfig | None, what: str) -> PreTrainedConfig:
    """An InternVLConfig sub-config, typed: InternVLConfig turns dict / missing sub-configs into objects."""
    assert config is not None and not isinstance(config, dict), f"InternVLConfig.{what} was not built"
    return config


# -- the model ----------------------------------------------------------------------------------------------------
class DrivingVLA(nn.Module):
    """InternVL backbone + nav MLP f_nav + action queries q_p, q_w + waypoint heads psi_p, psi_w."""

    def __init__(self, config: VLAConfig, backbone: InternVLForConditionalGeneration, ids: SpecialTokenIds):
        super().__init__()
        self.config = config
        self.ids = ids
        self.backbone = backbone
        bb = backbone.config
        hidden = _sub_config(bb.text_config, "text_config").hidden_size
        q = config.num_query_tokens
        self.nav_encoder = mlp(config.nav_dim, config.head_hidden_size, hidden * config.num_nav_tokens)
        self.path_queries = nn.Parameter(torch.randn(q, hidden) * 0.02)  # q_p
        self.speed_queries = nn.Parameter(torch.randn(q, hidden) * 0.02)  # q_w
        self.path_head = mlp(q * hidden, config.head_hidden_size, 2 * config.num_path_waypoints)  # psi_p
        self.speed_head = mlp(q * hidden, config.head_hidden_size, 2 * config.num_speed_waypoints)  # psi_w
        vision = _sub_config(bb.vision_config, "vision_config")
        tile = int(vision.image_size[0])
        side = (tile // int(vision.patch_size[0])) * bb.downsample_ratio
        self.spec = InputSpec(
            image_height=config.image_height,
            image_width=config.image_width,
            num_tiles=config.num_tiles,
            tile_size=tile,
            tokens_per_tile=int(side) ** 2,
            nav_dim=config.nav_dim,
            num_nav_tokens=config.num_nav_tokens,
            num_query_tokens=q,
            max_prompt_tokens=config.max_prompt_tokens,
            max_answer_tokens=config.max_answer_tokens,
            position_scale=config.position_scale,
            speed_scale=config.speed_scale,
            ids=ids,
        )

    @property
    def feature_dim(self) -> int:
        """Size of h_t."""
        return _sub_config(self.backbone.config.text_config, "text_config").hidden_size

    @property
    def language_model(self) -> nn.Module:
        return self.backbone.model.language_model

    def _vision_trainable(self) -> bool:
        model = self.backbone.model
        params = [*model.vision_tower.parameters(), *model.multi_modal_projector.parameters()]
        return any(p.requires_grad for p in params)

    def _scatter(self, embeds: torch.Tensor, mask: torch.Tensor, values: torch.Tensor, what: str) -> torch.Tensor:
        expected = values.shape[0] * values.shape[1]
        if int(mask.sum()) != expected:
            raise ValueError(
                f"{what}: {int(mask.sum())} placeholder tokens in the batch, {expected} expected "
                "(build the batch with the VLA's preprocess)"
            )
        return embeds.masked_scatter(mask.unsqueeze(-1), values.to(embeds.dtype))

    def embed_inputs(self, batch: VLABatch) -> torch.Tensor:
        """TI(e_I, e_nav, e_l) plus the queries: token embeddings with the placeholders filled."""
        ids, spec = batch.input_ids, self.spec
        special = self.ids
        nav_mask, path_mask, speed_mask = ids == special.nav, ids == special.path_query, ids == special.speed_query
        image_mask = ids == special.image_context
        # Placeholders are overwritten below: embed them as pad, so their ids need not exist in the vocab.
        text_ids = ids.masked_fill(nav_mask | path_mask | speed_mask | image_mask, special.pad)
        embeds = self.backbone.get_input_embeddings()(text_ids)
        b = ids.shape[0]
        with torch.set_grad_enabled(torch.is_grad_enabled() and self._vision_trainable()):
            image = self.backbone.model.get_image_features(pixel_values=batch.pixel_values, return_dict=True)
        image_features = image.pooler_output  # (B * tiles, tokens_per_tile, hidden), tile-major per sample
        if image_features.shape[0] != b * spec.num_tiles:
            raise ValueError(f"{image_features.shape[0]} image tiles for {b} samples x {spec.num_tiles} tiles")
        embeds = self._scatter(embeds, image_mask, image_features, "image")
        nav = self.nav_encoder(batch.nav.float()).view(b, spec.num_nav_tokens, -1)
        embeds = self._scatter(embeds, nav_mask, nav, "navigation")
        embeds = self._scatter(embeds, path_mask, self.path_queries.expand(b, -1, -1), "path query")
        return self._scatter(embeds, speed_mask, self.speed_queries.expand(b, -1, -1), "speed query")

    def forward(self, batch: VLABatch, compute_language: bool = True) -> VLAOutput:
        """Waypoints and h_t; the LM head runs only with ``compute_language`` (off at RL time)."""
        embeds = self.embed_inputs(batch)
        hidden = self.language_model(inputs_embeds=embeds, attention_mask=batch.attention_mask).last_hidden_state
        b, q = hidden.shape[0], self.spec.num_query_tokens
        path_out = hidden[batch.input_ids == self.ids.path_query].view(b, q, -1).float()  # O_p
        speed_out = hidden[batch.input_ids == self.ids.speed_query].view(b, q, -1).float()  # O_w
        path = self.path_head(path_out.flatten(1)).view(b, self.config.num_path_waypoints, 2).cumsum(1)
        speed = self.speed_head(speed_out.flatten(1)).view(b, self.config.num_speed_waypoints, 2).cumsum(1)
        h = torch.cat([path_out, speed_out], dim=1).mean(1)
        logits = self.backbone.lm_head(hidden) if compute_language else None
        return VLAOutput(h=h, path=path, speed=speed, lm_logits=logits)

    def preprocess(self, observations: Sequence[Mapping[str, Any]], tokenizer, **labels: Any) -> VLABatch:
        """``vla_inputs.preprocess`` with this model's input spec."""
        return preprocess(observations, tokenizer, self.spec, **labels)

    @torch.no_grad()
    def plan(self, observations: Sequence[Mapping[str, Any]], tokenizer) -> VLAOutput:
        """RL-time inference: frozen, no language path, on the model's device."""
        device = next(self.parameters()).device
        return self(self.preprocess(observations, tokenizer).to(device), compute_language=False)


def configure_trainable(model: DrivingVLA) -> None:
    """Trainable: LoRA adapters + nav MLP + action queries + heads (+ InternViT / projector per config).

    The base LLM (incl. embeddings and lm_head) is frozen. The projector follows ``train_projector``
    (default frozen: with a frozen InternViT the pretrained projector already maps into the LLM space,
    and LoRA adapts the LLM to it, as in SimLingo's LoRA-on-the-LLM recipe).
    """
    config = model.config
    for name, parameter in model.named_parameters():
        if name.startswith(("nav_encoder.", "path_head.", "speed_head.")) or name in ("path_queries", "speed_queries"):
            parameter.requires_grad_(True)
        elif ".vision_tower." in name:
            parameter.requires_grad_(not config.freeze_vision)
        elif ".multi_modal_projector." in name:
            parameter.requires_grad_(config.train_projector)
        else:
            parameter.requires_grad_(is_lora_parameter(name))


def build_vla(config: VLAConfig, tokenizer, backbone: InternVLForConditionalGeneration | None = None) -> DrivingVLA:
    """Backbone (built or given) -> LoRA on its LLM -> the driving model -> trainable set."""
    config.validate()
    backbone = backbone if backbone is not None else build_backbone(config, tokenizer)
    if config.lora_r > 0:
        apply_lora(
            backbone.model.language_model, config.lora_r, config.lora_alpha, config.lora_dropout, config.lora_targets
        )
    model = DrivingVLA(config, backbone, special_token_ids(tokenizer))
    configure_trainable(model)
    return model


def vla_loss(
    output: VLAOutput,
    batch: VLABatch,
    path_weight: float = 1.0,
    speed_weight: float = 1.0,
    language_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """Smooth-L1 on path and speed waypoints + next-token cross-entropy on the answer tokens."""
    if batch.path_target is None or batch.speed_target is None:
        raise ValueError("the batch has no path_target / speed_target labels")
    pairs = (("path", output.path, batch.path_target), ("speed", output.speed, batch.speed_target))
    for what, prediction, target in pairs:
        if prediction.shape != target.shape:
            raise ValueError(f"{what} target shape {tuple(target.shape)} != prediction {tuple(prediction.shape)}")
    losses = {
        "path": F.smooth_l1_loss(output.path, batch.path_target.to(output.path.dtype)),
        "speed": F.smooth_l1_loss(output.speed, batch.speed_target.to(output.speed.dtype)),
    }
    total = path_weight * losses["path"] + speed_weight * losses["speed"]
    if output.lm_logits is not None and batch.labels is not None:
        logits = output.lm_logits[:, :-1].float()
        targets = batch.labels[:, 1:]
        if bool((targets != IGNORE_INDEX).any()):
            losses["language"] = F.cross_entropy(
                logits.reshape(-1, logits.shape[-1]), targets.reshape(-1), ignore_index=IGNORE_INDEX
            )
            total = total + language_weight * losses["language"]
    losses["loss"] = total
    return losses
