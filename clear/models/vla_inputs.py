"""Env observations (numpy dicts from ``clear/Drive-v0``) -> VLA input tensors.

Token layout of one sample (right-padded to the longest row of the batch, or to the longest a prompt may
make it with ``full_length``):

    [<s>] <img> <IMG_CONTEXT> x (num_tiles * tokens_per_tile) </img> <NAV> x num_nav_tokens
    prompt tokens (<= max_prompt_tokens) <PATH_QUERY> x Q <SPEED_QUERY> x Q
    [question tokens (<= max_prompt_tokens)] [answer tokens </s>] <pad>...

The model replaces the embeddings at the placeholders: ``<IMG_CONTEXT>`` with the InternViT + pixel
shuffle + projector features of the image tiles (tile-major, like InternVL), ``<NAV>`` with the nav MLP
output, the queries with the learned q_p / q_w.

Everything before the action queries is exactly what RL-time planning has: the observation's image,
navigation and prompt (``obs["prompt"]``, the env's own). IL-only text (a VQA question, the answer or
commentary) comes *after* the queries: under the causal mask the query outputs (and so h_t, the path and
the speed waypoints) do not depend on it, so RL (no question, no answer, language path off) sees exactly
the features IL trained. A question must therefore be passed as ``questions``, never appended to the
prompt. ``labels`` hold the answer token ids (and the closing ``</s>``) and -100 elsewhere.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from clear.models.tokenizer import SpecialTokenIds

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # InternVL's image normalisation
IMAGENET_STD = (0.229, 0.224, 0.225)
IGNORE_INDEX = -100
NUM_COMMANDS = 4  # follow lane, change left, change right, take exit (clear.envs.drive_env.COMMANDS)


@dataclass(frozen=True)
class InputSpec:
    """Everything ``preprocess`` needs to know about a built VLA (``DrivingVLA.spec``)."""

    image_height: int
    image_width: int
    num_tiles: int
    tile_size: int  # the vision encoder's input size; tiles are resized to it when they differ
    tokens_per_tile: int
    nav_dim: int
    num_nav_tokens: int
    num_query_tokens: int
    max_prompt_tokens: int
    max_answer_tokens: int
    position_scale: float
    speed_scale: float
    ids: SpecialTokenIds

    @property
    def num_image_tokens(self) -> int:
        return self.num_tiles * self.tokens_per_tile


@dataclass
class VLABatch:
    """Model inputs for B samples (and IL targets when given)."""

    input_ids: torch.Tensor  # (B, L) long
    attention_mask: torch.Tensor  # (B, L) long, 1 = real token
    pixel_values: torch.Tensor  # (B * num_tiles, 3, tile, tile) float, normalised
    nav: torch.Tensor  # (B, nav_dim) float, scaled
    labels: torch.Tensor | None = None  # (B, L) long answer ids, -100 elsewhere
    path_target: torch.Tensor | None = None  # (B, N_p, 2) ego-frame path waypoints [m]
    speed_target: torch.Tensor | None = None  # (B, N_w, 2) ego-frame speed waypoints [m]

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> VLABatch:
        moved = {}
        for item in fields(self):
            value = getattr(self, item.name)
            if value is not None:
                value = value.to(device)
                if dtype is not None and value.is_floating_point():
                    value = value.to(dtype)
            moved[item.name] = value
        return replace(self, **moved)

    def __len__(self) -> int:
        return self.input_ids.shape[0]


def image_to_tiles(images: np.ndarray | torch.Tensor, num_tiles: int, tile_size: int) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B * num_tiles, 3, tile, tile): split the width into tiles, resize, normalise."""
    pixels = torch.as_tensor(images)
    if pixels.ndim != 4 or pixels.shape[-1] != 3:
        raise ValueError(f"images must be (B, H, W, 3), got {tuple(pixels.shape)}")
    b, h, w, _ = pixels.shape
    pixels = pixels.permute(0, 3, 1, 2).float().div_(255.0)  # (B, 3, H, W)
    tiles = pixels.reshape(b, 3, h, num_tiles, w // num_tiles).permute(0, 3, 1, 2, 4)
    tiles = tiles.reshape(b * num_tiles, 3, h, w // num_tiles)
    if tiles.shape[-2:] != (tile_size, tile_size):
        tiles = F.interpolate(tiles, size=(tile_size, tile_size), mode="bilinear", align_corners=False)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (tiles - mean) / std


def nav_vector(observation: Mapping[str, Any], spec: InputSpec) -> np.ndarray:
    """[target points / position_scale (flattened), command one-hot, speed / s, speed limit / s]."""
    targets = np.asarray(observation["target_points"], dtype=np.float32).reshape(-1) / spec.position_scale
    command = np.zeros(NUM_COMMANDS, dtype=np.float32)
    command[int(observation["command"])] = 1.0
    speed = np.asarray(observation["speed"], dtype=np.float32).reshape(1) / spec.speed_scale
    limit = np.asarray(observation["speed_limit"], dtype=np.float32).reshape(1) / spec.speed_scale
    vector = np.concatenate([targets, command, speed, limit])
    if vector.shape[0] != spec.nav_dim:
        raise ValueError(
            f"navigation vector has {vector.shape[0]} entries ({targets.shape[0] // 2} target "
            f"points), but the VLA's nav_dim is {spec.nav_dim}"
        )
    return vector


def _check_text_ids(rows: list[list[int]], spec: InputSpec, what: str) -> None:
    reserved = {
        spec.ids.image_context,
        spec.ids.image_start,
        spec.ids.image_end,
        spec.ids.nav,
        spec.ids.path_query,
        spec.ids.speed_query,
    }
    for index, row in enumerate(rows):
        if reserved.intersection(row):
            raise ValueError(f"{what} {index} contains a VLA placeholder token (e.g. <NAV>, <IMG_CONTEXT>)")


def preprocess(
    observations: Sequence[Mapping[str, Any]],
    tokenizer,
    spec: InputSpec,
    answers: Sequence[str] | None = None,
    path_targets: Any = None,
    speed_targets: Any = None,
    questions: Sequence[str] | None = None,
    full_length: bool = False,
) -> VLABatch:
    """Collate env observations (and optional IL answers / waypoint labels) into a ``VLABatch``.

    ``questions`` (IL only, needs ``answers``): text the answer responds to, placed after the action
    queries (see the module docstring); an empty string means none for that sample. ``full_length``: pad
    every row to the longest a prompt may make it (``max_prompt_tokens``), not to the batch's longest, so
    the tensor shapes, and with them the arithmetic, do not depend on the other samples of the batch.
    """
    if not observations:
        raise ValueError("no observations to preprocess")
    expected = (spec.image_height, spec.image_width, 3)
    for index, obs in enumerate(observations):
        shape = tuple(np.shape(obs["image"]))
        if shape != expected:
            raise ValueError(
                f"observation {index}: image shape {shape}, the VLA expects {expected} "
                "(config keys image_height / image_width)"
            )
    images = np.stack([np.asarray(obs["image"], dtype=np.uint8) for obs in observations])
    pixel_values = image_to_tiles(images, spec.num_tiles, spec.tile_size)
    nav = torch.from_numpy(np.stack([nav_vector(obs, spec) for obs in observations]))

    ids = spec.ids
    prompts = tokenizer([str(obs["prompt"]) for obs in observations], add_special_tokens=False)["input_ids"]
    prompts = [row[: spec.max_prompt_tokens] for row in prompts]
    _check_text_ids(prompts, spec, "prompt")
    if answers is not None:
        if len(answers) != len(observations):
            raise ValueError(f"{len(answers)} answers for {len(observations)} observations")
        answer_ids = tokenizer(list(answers), add_special_tokens=False)["input_ids"]
        answer_ids = [row[: spec.max_answer_tokens] + [ids.eos] for row in answer_ids]
        _check_text_ids(answer_ids, spec, "answer")
    question_ids: list[list[int]] = [[] for _ in observations]
    if questions is not None:
        if answers is None:
            raise ValueError("questions need answers (a question is IL language supervision)")
        if len(questions) != len(observations):
            raise ValueError(f"{len(questions)} questions for {len(observations)} observations")
        question_ids = [
            row[: spec.max_prompt_tokens] if text else []
            for text, row in zip(
                questions, tokenizer([str(q) for q in questions], add_special_tokens=False)["input_ids"], strict=True
            )
        ]
        _check_text_ids(question_ids, spec, "question")
    prefix = ([ids.bos] if ids.bos is not None else []) + [ids.image_start]
    prefix += [ids.image_context] * spec.num_image_tokens + [ids.image_end] + [ids.nav] * spec.num_nav_tokens
    queries = [ids.path_query] * spec.num_query_tokens + [ids.speed_query] * spec.num_query_tokens
    rows, label_rows = [], []
    for index, prompt in enumerate(prompts):
        row = prefix + prompt + queries + question_ids[index]  # the question is context, not a target
        answer = answer_ids[index] if answers is not None else []
        label_rows.append([IGNORE_INDEX] * len(row) + answer)
        rows.append(row + answer)
    length = max(len(row) for row in rows)
    if full_length:
        length = max(length, len(prefix) + spec.max_prompt_tokens + len(queries))
    input_ids = torch.full((len(rows), length), ids.pad, dtype=torch.long)
    attention_mask = torch.zeros((len(rows), length), dtype=torch.long)
    labels = torch.full((len(rows), length), IGNORE_INDEX, dtype=torch.long)
    for index, (row, label_row) in enumerate(zip(rows, label_rows, strict=True)):
        input_ids[index, : len(row)] = torch.tensor(row)
        attention_mask[index, : len(row)] = 1
        labels[index, : len(row)] = torch.tensor(label_row)
    return VLABatch(
        input_ids=input_ids,
        attention_mask=attention_mask,
        pixel_values=pixel_values,
        nav=nav,
        labels=labels if answers is not None else None,
        path_target=None if path_targets is None else torch.as_tensor(np.asarray(path_targets), dtype=torch.float32),
        speed_target=None if speed_targets is None else torch.as_tensor(np.asarray(speed_targets), dtype=torch.float32),
    )
