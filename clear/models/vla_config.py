"""``VLAConfig``: the VLA's architecture and adaptation settings (stored in every checkpoint), and its presets.

Its own module so that the backbone builders (``vla_backbone``) and the model (``vla``) both read it
without an import circle.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from clear.config import ConfigError, check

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
