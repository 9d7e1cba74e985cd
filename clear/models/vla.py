"""SimLingo-style driving VLA on transformers' InternVL (InternViT + pixel shuffle + projector + Qwen2).

    e_I = f_vis(tiles)   e_nav = f_nav(n_t)   e_l = f_tok(l_t)
    [h_t, O_p, O_w] = F_theta(TI(e_I, e_nav, e_l), q_p, q_w)
    P_hat = cumsum(psi_p(O_p))  (B, N_p, 2)      W_hat = cumsum(psi_w(O_w))  (B, N_w, 2)

The backbone is ``InternVLForConditionalGeneration`` (its ``.model`` is ``InternVLModel``; its
``lm_head`` is the language path). ``tiny`` builds it from the config fields below with random weights;
``internvl3-1b`` loads ``OpenGVLab/InternVL3-1B-hf`` from a local dir / the local HF cache only.
h_t, the driving feature the RL stage consumes, is the mean of the 2Q action-query outputs (B, hidden).
The settings are ``vla_config.VLAConfig``, the backbone and tokenizer builders ``vla_backbone.py``.
The token layout is documented in ``vla_inputs.py``; LoRA and the trainable set in ``lora.py`` and
``configure_trainable``; checkpoints in ``checkpoint.py``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import nn

from clear.models.lora import apply_lora, is_lora_parameter
from clear.models.tokenizer import SpecialTokenIds, special_token_ids
from clear.models.vla_backbone import build_backbone
from clear.models.vla_config import VLAConfig
from clear.models.vla_inputs import IGNORE_INDEX, InputSpec, VLABatch, preprocess

if TYPE_CHECKING:  # no transformers import at module load
    from transformers import InternVLForConditionalGeneration, PreTrainedConfig


@dataclass
class VLAOutput:
    """What one VLA forward returns."""

    h: torch.Tensor  # (B, hidden) driving feature h_t (mean of the action-query outputs), float32
    path: torch.Tensor  # (B, N_p, 2) P_hat, ego frame [m], float32
    speed: torch.Tensor  # (B, N_w, 2) W_hat, ego frame [m], float32
    lm_logits: torch.Tensor | None = None  # (B, L, vocab) language-path logits; None with compute_language=False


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
    def plan(self, observations: Sequence[Mapping[str, Any]], tokenizer, rows: int | None = None) -> VLAOutput:
        """RL-time inference: frozen, no language path, on the model's device.

        ``rows``: run every forward on exactly this many samples of full-length token rows (the last sample
        repeated to fill the last forward), so each sample's outputs are bit-identical however many other
        observations it is batched with. CPU kernels pick their blocking by the matrix shapes, and the
        last bits of a sample's plan then depend on the batch around it (~1e-6 m here); a policy acting on
        plans (``clear.models.acting.FrozenVLAPolicy``) would otherwise drive differently on another pool
        shape. None: one forward of the batch as it is, padded to its longest prompt.
        """
        device = next(self.parameters()).device
        if rows is None:
            return self(self.preprocess(observations, tokenizer).to(device), compute_language=False)
        observations = list(observations)
        outputs = []
        for start in range(0, len(observations), rows):
            chunk = observations[start : start + rows]
            chunk += [chunk[-1]] * (rows - len(chunk))
            batch = self.preprocess(chunk, tokenizer, full_length=True).to(device)
            outputs.append(self(batch, compute_language=False))
        kept = len(observations)
        return VLAOutput(
            h=torch.cat([out.h for out in outputs])[:kept],
            path=torch.cat([out.path for out in outputs])[:kept],
            speed=torch.cat([out.speed for out in outputs])[:kept],
        )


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
