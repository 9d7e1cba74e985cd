"""The SimLingo-style VLA: shapes, token layout, LoRA trainable set, overfitting, checkpoints, presets."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from clear.config import ConfigError, load_config
from clear.models.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from clear.models.lora import parameter_counts
from clear.models.synthetic import synthetic_observation
from clear.models.tokenizer import special_token_ids, tokenizer_from_json, tokenizer_to_json, train_tokenizer
from clear.models.vla import DrivingVLA, build_vla, vla_loss
from clear.models.vla_backbone import PretrainedWeightsNotFoundError, internvl3_1b_backbone_config
from clear.models.vla_config import VLAConfig

ANSWERS = [
    "Keep the lane and hold speed.",
    "Slow down, the car ahead brakes.",
    "Change to the left lane.",
    "Take the exit ahead.",
    "Accelerate to the speed limit.",
    "Brake now.",
    "Follow the lead car.",
    "Merge into the gap.",
]


def fake_observation(rng: np.random.Generator, index: int, speed: float | None = None) -> dict:
    return synthetic_observation(rng, index, speed)


def fake_labels(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.arange(1, 21, dtype=np.float32)
    path = np.stack([np.stack([x, c * x**2], -1) for c in rng.normal(size=n) * 0.02])
    t = 0.25 * np.arange(1, 13, dtype=np.float32)
    speed = np.stack([np.stack([t * v, np.zeros_like(t)], -1) for v in rng.uniform(2, 25, size=n)])
    return path.astype(np.float32), speed.astype(np.float32)


@pytest.fixture(scope="module")
def tokenizer():
    rng = np.random.default_rng(0)
    texts = [fake_observation(rng, i)["prompt"] for i in range(64)] + ANSWERS
    return train_tokenizer(texts, vocab_size=400)


@pytest.fixture()
def model(tokenizer) -> DrivingVLA:
    torch.manual_seed(0)
    return build_vla(VLAConfig(), tokenizer)


# -- config ----------------------------------------------------------------------------------------------------
def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match=r"'preset': must be one of tiny, internvl3-1b, got 'tiny-ish'"):
        VLAConfig(preset="tiny-ish").validate()
    with pytest.raises(ConfigError, match="'num_tiles'"):
        VLAConfig(num_tiles=3).validate()
    with pytest.raises(ConfigError, match="'nav_dim'"):
        VLAConfig(nav_dim=9).validate()
    with pytest.raises(ConfigError, match="'lora_dropout'"):
        VLAConfig(lora_dropout=1.5).validate()
    with pytest.raises(ConfigError, match="lora_rank"):
        VLAConfig.from_dict({"lora_rank": 8})
    path = tmp_path / "vla.yaml"
    path.write_text("lora_targets: [q_proj, v_proj]\nlora_r: 8\n")
    loaded = load_config(VLAConfig, path)  # the typed OmegaConf schema accepts str | list targets
    assert loaded.lora_targets == ["q_proj", "v_proj"] and loaded.lora_r == 8


def test_tokenizer_round_trip_and_special_tokens(tokenizer):
    ids = special_token_ids(tokenizer)
    assert (ids.pad, ids.bos, ids.eos) == (0, 1, 2)
    restored = tokenizer_from_json(tokenizer_to_json(tokenizer))
    text = "Current speed: 12.3 m/s. Command: take exit. Zebra!"  # unseen word: byte-level still encodes
    assert restored(text)["input_ids"] == tokenizer(text)["input_ids"]
    assert restored.decode(tokenizer(text, add_special_tokens=False)["input_ids"]) == text
    assert special_token_ids(restored) == ids
    with pytest.raises(ValueError, match="not a serialized VLA tokenizer"):
        tokenizer_from_json('{"format": "something-else"}')


# -- shapes and layout -----------------------------------------------------------------------------------------
def test_shapes_dtypes_and_token_layout(model, tokenizer):
    rng = np.random.default_rng(1)
    observations = [fake_observation(rng, i) for i in range(3)]
    path, speed = fake_labels(rng, 3)
    batch = model.preprocess(observations, tokenizer, answers=ANSWERS[:3], path_targets=path, speed_targets=speed)
    spec, ids = model.spec, model.ids
    assert (spec.tile_size, spec.tokens_per_tile, spec.num_image_tokens) == (64, 16, 32)
    assert batch.pixel_values.shape == (6, 3, 64, 64) and batch.pixel_values.dtype == torch.float32
    assert batch.nav.shape == (3, 10) and batch.nav.dtype == torch.float32
    assert batch.input_ids.dtype == torch.long and batch.input_ids.shape == batch.attention_mask.shape
    assert batch.labels.shape == batch.input_ids.shape
    # nav vector: targets / 50, command one-hot, speed / 30, limit / 30
    np.testing.assert_allclose(batch.nav[1, :4].numpy(), observations[1]["target_points"].reshape(-1) / 50, rtol=1e-6)
    assert batch.nav[1, 4:8].tolist() == [0.0, 1.0, 0.0, 0.0]
    np.testing.assert_allclose(batch.nav[1, 8:].numpy(), [observations[1]["speed"][0] / 30, 25 / 30], rtol=1e-6)
    # layout: <s> <img> <IMG_CONTEXT>x32 </img> <NAV> prompt <PATH_QUERY> <SPEED_QUERY> answer </s> <pad>...
    row = batch.input_ids[0].tolist()
    assert row[:2] == [ids.bos, ids.image_start] and row[2:34] == [ids.image_context] * 32
    assert row[34:36] == [ids.image_end, ids.nav]
    prompt = tokenizer(observations[0]["prompt"], add_special_tokens=False)["input_ids"]
    answer = tokenizer(ANSWERS[0], add_special_tokens=False)["input_ids"]
    q = 36 + len(prompt)
    assert row[36:q] == prompt and row[q : q + 2] == [ids.path_query, ids.speed_query]
    length = int(batch.attention_mask[0].sum())
    assert row[q + 2 : length] == answer + [ids.eos] and set(row[length:]) <= {ids.pad}
    labels = batch.labels[0].tolist()
    assert labels[q + 2 : length] == answer + [ids.eos] and set(labels[: q + 2] + labels[length:]) == {-100}
    # pixel values: the left half of the image is tile 0, normalised with ImageNet statistics
    left = torch.from_numpy(observations[0]["image"][:, :64]).permute(2, 0, 1).float() / 255
    mean, std = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1), torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    torch.testing.assert_close(batch.pixel_values[0], (left - mean) / std)

    output = model(batch)
    assert output.h.shape == (3, 128) and output.h.dtype == torch.float32
    assert output.path.shape == (3, 20, 2) and output.speed.shape == (3, 12, 2)
    assert output.path.dtype == output.speed.dtype == torch.float32
    assert output.lm_logits.shape == (*batch.input_ids.shape, len(tokenizer))
    losses = vla_loss(output, batch)
    assert set(losses) == {"path", "speed", "language", "loss"} and all(torch.isfinite(v) for v in losses.values())
    # heads predict deltas: the waypoints are their cumulative sum
    model.eval()
    with torch.no_grad():
        out = model(batch, compute_language=False)
        hidden = model.language_model(
            inputs_embeds=model.embed_inputs(batch), attention_mask=batch.attention_mask
        ).last_hidden_state
        o_p = hidden[batch.input_ids == ids.path_query]
        torch.testing.assert_close(out.path, model.path_head(o_p).view(3, 20, 2).cumsum(1))


def test_action_queries_do_not_see_the_answer(model, tokenizer):
    """Queries precede the answer: RL-time features equal IL-time features (causal mask)."""
    rng = np.random.default_rng(2)
    observations = [fake_observation(rng, i) for i in range(3)]
    model.eval()
    with torch.no_grad():
        with_answer = model(model.preprocess(observations, tokenizer, answers=ANSWERS[:3]))
        without = model.plan(observations, tokenizer)
    torch.testing.assert_close(with_answer.path, without.path, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(with_answer.h, without.h, atol=1e-5, rtol=1e-5)


QUESTIONS = ["How far ahead is the next vehicle in the ego lane?", "", "Which lane is the ego vehicle in?"]


def test_questions_follow_the_action_queries_and_are_not_targets(model, tokenizer):
    """IL-only text (VQA question + answer) sits after the queries: their features equal RL time's."""
    rng = np.random.default_rng(3)
    observations = [fake_observation(rng, i) for i in range(3)]
    batch = model.preprocess(observations, tokenizer, answers=ANSWERS[:3], questions=QUESTIONS)
    ids = model.ids
    row, labels = batch.input_ids[0].tolist(), batch.labels[0].tolist()
    prompt = tokenizer(observations[0]["prompt"], add_special_tokens=False)["input_ids"]
    question = tokenizer(QUESTIONS[0], add_special_tokens=False)["input_ids"]
    answer = tokenizer(ANSWERS[0], add_special_tokens=False)["input_ids"]
    q = 36 + len(prompt)
    assert row[36:q] == prompt and row[q : q + 2] == [ids.path_query, ids.speed_query]
    assert row[q + 2 : q + 2 + len(question)] == question  # the question after the queries ...
    assert set(labels[: q + 2 + len(question)]) == {-100}  # ... is context, not a target
    assert labels[q + 2 + len(question) : q + 3 + len(question) + len(answer)] == answer + [ids.eos]
    row1 = batch.input_ids[1].tolist()  # "" = no question: the answer follows the queries directly
    assert row1[row1.index(ids.speed_query) + 1] == tokenizer(ANSWERS[1], add_special_tokens=False)["input_ids"][0]
    model.eval()
    with torch.no_grad():
        il = model(batch)
        rl = model.plan(observations, tokenizer)
        # The layout the old pretrain used (question appended to the prompt) does change the features:
        # the check above is sensitive to where the question sits.
        in_prompt = [
            {**obs, "prompt": f"{obs['prompt']} {text}"} for obs, text in zip(observations, QUESTIONS, strict=True)
        ]
        moved = model(model.preprocess(in_prompt, tokenizer, answers=ANSWERS[:3]))
    torch.testing.assert_close(il.h, rl.h, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(il.path, rl.path, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(il.speed, rl.speed, atol=1e-5, rtol=1e-5)
    assert not torch.allclose(moved.h[0], rl.h[0], atol=1e-4)
    with pytest.raises(ValueError, match="questions need answers"):
        model.preprocess(observations, tokenizer, questions=QUESTIONS)


def test_label_settings_must_match_the_dataset():
    labels = {"num_path": 20, "path_spacing": 1.0, "num_speed": 12, "speed_dt": 0.25}
    VLAConfig().check_labels(labels, "data/")
    with pytest.raises(ConfigError, match="config key 'speed_waypoint_dt'.*labels.speed_dt = 0.5"):
        VLAConfig().check_labels({**labels, "speed_dt": 0.5}, "data/")
    with pytest.raises(ConfigError, match="config key 'num_speed_waypoints'"):
        VLAConfig().check_labels({**labels, "num_speed": 8}, "data/")
    with pytest.raises(ConfigError, match="config key 'speed_waypoint_dt'"):
        VLAConfig(speed_waypoint_dt=0.0).validate()


def test_disabled_language_path_skips_the_lm_head(model, tokenizer):
    calls = []
    hook = model.backbone.lm_head.register_forward_hook(lambda *args: calls.append(1))
    try:
        batch = model.preprocess([fake_observation(np.random.default_rng(3), 0)], tokenizer)
        output = model(batch, compute_language=False)
        assert output.lm_logits is None and calls == []
        assert model(batch).lm_logits is not None and calls == [1]
    finally:
        hook.remove()


def test_real_env_observations(model, tokenizer):
    from clear.envs import make_env

    env = make_env(suite="bench2drive", route_id=20)
    first, _ = env.reset(seed=0)
    second, *_ = env.step(env.expert_action())
    env.close()
    output = model.plan([first, second], tokenizer)
    assert output.path.shape == (2, 20, 2) and output.h.shape == (2, model.feature_dim)
    assert torch.isfinite(output.path).all() and torch.isfinite(output.h).all()


def test_bad_inputs_fail_clearly(model, tokenizer):
    obs = fake_observation(np.random.default_rng(4), 0)
    with pytest.raises(ValueError, match="image_height / image_width"):
        model.preprocess([{**obs, "image": np.zeros((32, 64, 3), np.uint8)}], tokenizer)
    with pytest.raises(ValueError, match="placeholder"):
        model.preprocess([{**obs, "prompt": "go <NAV> now"}], tokenizer)
    with pytest.raises(ValueError, match="nav_dim"):
        model.preprocess([{**obs, "target_points": np.zeros((3, 2), np.float32)}], tokenizer)


# -- LoRA and the trainable set --------------------------------------------------------------------------------
def test_lora_trainable_set_and_count(model):
    config = model.config
    llm = model.language_model
    adapted = {name: module.base_layer for name, module in llm.named_modules() if hasattr(module, "base_layer")}
    llm_linear_leaves = {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}
    assert len(adapted) == 7 * config.tiny_text_layers
    assert {name.rsplit(".", 1)[-1] for name in adapted} == llm_linear_leaves
    lora = sum(config.lora_r * (base.in_features + base.out_features) for base in adapted.values())
    hidden, head_hidden = config.tiny_text_hidden_size, config.head_hidden_size

    def mlp_size(inputs: int, outputs: int) -> int:
        return inputs * head_hidden + head_hidden + head_hidden * outputs + outputs

    heads = (
        mlp_size(config.nav_dim, hidden * config.num_nav_tokens)
        + mlp_size(hidden, 2 * config.num_path_waypoints)
        + mlp_size(hidden, 2 * config.num_speed_waypoints)
        + 2 * config.num_query_tokens * hidden
    )
    counts = parameter_counts(model)
    assert counts["trainable_lora"] == lora == 155_648
    assert counts["trainable"] == lora + heads
    assert counts["total"] == sum(p.numel() for p in {id(p): p for p in model.parameters()}.values())
    trainable = {name for name, p in model.named_parameters() if p.requires_grad}
    for name in trainable:
        assert (
            ".lora_A." in name
            or ".lora_B." in name
            or name in ("path_queries", "speed_queries")
            or name.split(".")[0] in ("nav_encoder", "path_head", "speed_head")
        ), name
    assert not any(p.requires_grad for p in model.backbone.model.vision_tower.parameters())
    assert not any(p.requires_grad for p in model.backbone.model.multi_modal_projector.parameters())
    assert not model.backbone.lm_head.weight.requires_grad


def test_lora_target_list_and_vision_options(tokenizer):
    model = build_vla(VLAConfig(lora_targets=["q_proj", "v_proj"], freeze_vision=False), tokenizer)
    adapted = [name for name, module in model.named_modules() if hasattr(module, "lora_A")]
    assert len(adapted) == 2 * 2 and all(".language_model." in name for name in adapted)  # not InternViT's q_proj
    assert all(p.requires_grad for p in model.backbone.model.vision_tower.parameters())
    with pytest.raises(ValueError, match=r"lora_targets.*'qkv'"):
        build_vla(VLAConfig(lora_targets=["qkv"]), tokenizer)
    no_lora = build_vla(VLAConfig(lora_r=0), tokenizer)
    assert parameter_counts(no_lora).get("trainable_lora", 0) == 0


# -- learning ----------------------------------------------------------------------------------------------------
def test_tiny_vla_overfits_a_handful_of_samples(model, tokenizer):
    rng = np.random.default_rng(5)
    observations = [fake_observation(rng, i) for i in range(8)]
    path, speed = fake_labels(rng, 8)
    batch = model.preprocess(observations, tokenizer, answers=ANSWERS, path_targets=path, speed_targets=speed)

    def evaluate() -> dict[str, float]:
        model.eval()
        with torch.no_grad():
            losses = vla_loss(model(batch), batch)
        model.train()
        return {key: value.item() for key, value in losses.items()}

    before = evaluate()
    waypoint_before = before["path"] + before["speed"]
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # steadier than 2 threads when other jobs share the 2 cores
    try:
        for step in range(1, 201):
            loss = vla_loss(model(batch), batch)["loss"]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if step % 25 == 0:
                after = evaluate()
                waypoints_learned = after["path"] + after["speed"] < waypoint_before / 20
                if waypoints_learned and after["language"] < 0.8 * before["language"]:
                    break
    finally:
        torch.set_num_threads(threads)
    waypoint_after = after["path"] + after["speed"]
    assert waypoint_after < waypoint_before / 10, (before, after)
    assert after["language"] < 0.85 * before["language"], (before, after)


# -- checkpoints ---------------------------------------------------------------------------------------------------
def test_checkpoint_round_trip_is_exact(model, tokenizer, tmp_path):
    rng = np.random.default_rng(6)
    observations = [fake_observation(rng, i) for i in range(3)]
    with torch.no_grad():  # make the trainable tensors differ from a fresh build
        for parameter in model.parameters():
            if parameter.requires_grad:
                parameter.add_(0.01 * torch.randn_like(parameter))
    model.eval()
    path = tmp_path / "ckpt" / "vla.pt"
    save_checkpoint(
        path,
        model,
        tokenizer,
        extra={"step": 7, "metrics": {"l2": 0.5}, "lr": [1e-3, 2e-3], "optimizer": {"exp_avg": torch.ones(3)}},
    )
    assert [p.name for p in path.parent.iterdir()] == ["vla.pt"]  # no temp file left behind
    raw = torch.load(path, weights_only=True)
    assert raw["weights"] == "full" and raw["config"]["preset"] == "tiny" and isinstance(raw["tokenizer"], str)
    loaded, loaded_tokenizer, extra = load_checkpoint(path)
    assert extra["step"] == 7 and extra["metrics"] == {"l2": 0.5}
    assert torch.equal(extra["optimizer"]["exp_avg"], torch.ones(3))
    assert loaded.config == model.config and not loaded.training
    with torch.no_grad():
        expected = model(model.preprocess(observations, tokenizer, answers=ANSWERS[:3]))
        actual = loaded(loaded.preprocess(observations, loaded_tokenizer, answers=ANSWERS[:3]))
    for name in ("h", "path", "speed", "lm_logits"):
        assert torch.equal(getattr(expected, name), getattr(actual, name)), name
    assert parameter_counts(loaded) == parameter_counts(model)


def test_checkpoint_errors_name_the_file(model, tokenizer, tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(TypeError, match=r"extra\['when'\]"):
        save_checkpoint(tmp_path / "bad.pt", model, tokenizer, extra={"when": object()})
    path = save_checkpoint(tmp_path / "vla.pt", model, tokenizer, extra={})
    data = path.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        load_checkpoint(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="garbage.pt"):
        read_checkpoint(garbage)
    other = tmp_path / "other.pt"
    torch.save({"model": 1}, other)
    with pytest.raises(CheckpointError, match="other.pt is not a VLA checkpoint"):
        load_checkpoint(other)


# -- the internvl3-1b preset -------------------------------------------------------------------------------------
def test_internvl3_1b_architecture_on_meta_device(tokenizer):
    from transformers import InternVLForConditionalGeneration, InternVLModel, InternVLVisionModel, Qwen2Model

    config = VLAConfig(preset="internvl3-1b")
    with torch.device("meta"):
        backbone = InternVLForConditionalGeneration(internvl3_1b_backbone_config())
        model = build_vla(config, tokenizer, backbone=backbone)
    assert isinstance(model.backbone.model, InternVLModel)
    assert isinstance(model.backbone.model.vision_tower, InternVLVisionModel)
    assert isinstance(model.language_model, Qwen2Model)
    assert model.backbone.model.language_model.embed_tokens.weight.device.type == "meta"
    assert (model.spec.tile_size, model.spec.tokens_per_tile, model.feature_dim) == (448, 256, 896)
    counts = parameter_counts(model)
    base = sum(p.numel() for name, p in model.backbone.named_parameters() if "lora_" not in name)
    assert base == 938_119_296  # InternViT-300M + projector + Qwen2.5-0.5B + untied lm_head
    lora_expected = 0
    for module in model.language_model.modules():
        if hasattr(module, "base_layer"):
            lora_expected += 32 * (module.base_layer.in_features + module.base_layer.out_features)
    assert counts["trainable_lora"] == lora_expected == 17_596_416  # r=32 on 7 x 24 LLM Linear layers
    assert not any(p.requires_grad for p in model.backbone.model.vision_tower.parameters())


def test_internvl3_1b_missing_weights_message(tokenizer, tmp_path):
    missing = tmp_path / "no-such-dir"
    with pytest.raises(PretrainedWeightsNotFoundError, match=rf"{re.escape(str(missing))}.*pretrained_path"):
        build_vla(VLAConfig(preset="internvl3-1b", pretrained_path=str(missing)), tokenizer)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=rf"{re.escape(str(empty))}.*safetensors"):
        build_vla(VLAConfig(preset="internvl3-1b", pretrained_path=str(empty)), tokenizer)
    with pytest.raises(PretrainedWeightsNotFoundError, match="nobody/not-a-model.*local_files_only"):
        build_vla(VLAConfig(preset="internvl3-1b", pretrained_path="nobody/not-a-model"), tokenizer)


def test_unknown_preset_fails_before_building(tokenizer):
    with pytest.raises(ConfigError, match="'preset': must be one of .*, got 'internvl9'"):
        build_vla(VLAConfig(preset="internvl9"), tokenizer)


def test_pretrained_preset_loads_local_weights_and_saves_only_trainable(tokenizer, tmp_path):
    """The internvl3-1b code path (from_pretrained, local tokenizer, trainable-only checkpoint) on a
    tiny InternVL saved the way the real one is (config.json + safetensors + tokenizer files)."""
    from clear.models.vla_backbone import build_backbone

    local = tmp_path / "InternVL3-1B-hf"
    build_backbone(VLAConfig(), tokenizer).save_pretrained(local)
    tokenizer.save_pretrained(local)
    config = VLAConfig(preset="internvl3-1b", pretrained_path=str(local))
    from clear.models.vla_backbone import build_tokenizer

    local_tokenizer = build_tokenizer(config)
    assert special_token_ids(local_tokenizer) == special_token_ids(tokenizer)
    model = build_vla(config, local_tokenizer).eval()
    with torch.no_grad():
        for parameter in model.parameters():
            if parameter.requires_grad:
                parameter.add_(0.01 * torch.randn_like(parameter))
    path = save_checkpoint(tmp_path / "vla.pt", model, local_tokenizer, extra={"stage": "pretrain"})
    raw = read_checkpoint(path)
    trainable = {name for name, p in model.named_parameters() if p.requires_grad}
    assert raw["weights"] == "trainable" and set(raw["state_dict"]) == trainable
    loaded, loaded_tokenizer, extra = load_checkpoint(path)
    observations = [fake_observation(np.random.default_rng(7), i) for i in range(2)]
    with torch.no_grad():
        expected, actual = model.plan(observations, local_tokenizer), loaded.plan(observations, loaded_tokenizer)
    assert torch.equal(expected.path, actual.path) and torch.equal(expected.h, actual.h)
    assert extra == {"stage": "pretrain"}
    with pytest.raises(PretrainedWeightsNotFoundError, match="moved-away"):
        load_checkpoint(path, pretrained_path=str(tmp_path / "moved-away"))
