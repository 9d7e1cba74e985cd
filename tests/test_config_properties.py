"""Properties over many random inputs (hypothesis): config overrides, the bootstrap, the paired difference, GAE.

- ``load_config`` with any override list gives a valid config or a one-line ``ConfigError`` naming a config
  key, never another exception (list indices such as ``suites.0=x``, unparsable YAML, a value for a whole
  section included);
- ``bootstrap_ci``'s interval holds the sample mean and lies within the sample's range;
- ``paired_difference`` is antisymmetric: A vs B is minus B vs A, interval included;
- ``compute_gae`` equals a plain per-env, per-step loop for any mix of terminations and truncations.

Each property draws a modest number of examples (no deadline: the first config load imports a stage).
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import DictConfig, ListConfig, OmegaConf

from clear.config import ConfigError, load_config
from clear.eval import EpisodeResult, bootstrap_ci, paired_difference
from clear.rl import compute_gae, successor_values

PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# -- config overrides ---------------------------------------------------------------------------------------
def _stage_schemas() -> dict[str, tuple[type, object]]:
    from pipelines import evaluate, finetune, full, prep, pretrain

    return {
        module.__name__.rsplit(".", 1)[1]: (schema, module.DEFAULT_CONFIG)
        for module, schema in (
            (prep, prep.PrepConfig),
            (pretrain, pretrain.PretrainConfig),
            (finetune, finetune.FinetuneConfig),
            (evaluate, evaluate.EvaluateConfig),
            (full, full.FullConfig),
        )
    }


def _dotted_keys(node: object, prefix: str = "") -> list[str]:
    """Every key path of a config, sections and list elements (``suites.0``) included."""
    keys: list[str] = []
    if isinstance(node, DictConfig):
        items = [(str(k), node._get_node(k)) for k in node.keys()]
    elif isinstance(node, ListConfig):
        items = [(str(i), node._get_node(i)) for i in range(len(node))]
    else:
        return keys
    for name, child in items:
        key = f"{prefix}{name}"
        keys.append(key)
        keys.extend(_dotted_keys(child, key + "."))
    return keys


VALUES = st.one_of(
    st.sampled_from(
        ["1", "0", "-1", "2.5", "1e9", "true", "false", "null", "x", "bench2drive", "[]", "[1, 2]", "[a, {b: 1}]"]
        + ["{}", "{a: 1}", "[", "{", "'", "*alias", "&a b", "!!python/object:os.system x", "${nope}", "a: b", "- a"]
    ),
    st.text(max_size=8),  # anything at all, control characters included
)


def _overrides(keys: list[str]) -> st.SearchStrategy[list[str]]:
    sections = sorted({key.rsplit(".", 1)[0] for key in keys if "." in key})
    key = st.one_of(
        st.sampled_from(keys),  # a real key (or a list's element)
        st.sampled_from(keys).map(lambda k: f"{k}.0"),  # an index below it
        st.sampled_from(keys).map(lambda k: f"{k}.0.b"),  # a.0.b=x
        st.builds(lambda s, n: f"{s}.{n}", st.sampled_from(sections), st.from_regex(r"[a-z_]{1,8}", fullmatch=True)),
        st.from_regex(r"[a-z_][a-z0-9_]{0,8}(\.[a-z0-9_]{1,8}){0,2}", fullmatch=True),
    )
    return st.lists(st.builds(lambda k, v: f"{k}={v}", key, VALUES), max_size=4)


@functools.cache
def _stage(name: str) -> tuple[type, object, list[str]]:
    """A stage's schema, default YAML file and every key path of its default config."""
    schema, default = _stage_schemas()[name]
    return schema, default, _dotted_keys(OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.load(default)))


# One config load per example costs ~0.1-0.5 s (the pipeline's is the largest): 50 examples over all stages.
@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), stage=st.sampled_from(["prep", "pretrain", "finetune", "evaluate", "full"]))
def test_any_override_list_gives_a_config_or_one_line_naming_a_key(data, stage):
    schema, default, keys = _stage(stage)
    overrides = data.draw(_overrides(keys), label="overrides")
    try:
        config = load_config(schema, default, overrides)
    except ConfigError as error:
        message = str(error)
        assert "\n" not in message, message
        assert "config key '" in message, message
        named = message.split("config key '", 1)[1].split("'", 1)[0]
        assert named and named != "None", message
    else:
        assert isinstance(config, schema)


def test_a_list_index_override_names_its_key():
    from pipelines.evaluate import DEFAULT_CONFIG, EvaluateConfig

    for item, key in (("suites.0=x", "suites.0"), ("video.routes.0.suite=x", "video.routes.0.suite")):
        with pytest.raises(ConfigError, match=rf"^config key '{key}': a list is set whole"):
            load_config(EvaluateConfig, DEFAULT_CONFIG, ["seeds=1", item])


# -- the bootstrap and the paired difference --------------------------------------------------------------------
FINITE = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


@PROPERTY
@given(
    values=st.lists(FINITE, min_size=1, max_size=30),
    confidence=st.floats(min_value=0.5, max_value=0.99),
    resamples=st.integers(min_value=200, max_value=2000),
    seed=st.integers(min_value=0, max_value=2**16),
)
def test_the_bootstrap_interval_holds_the_mean_within_the_sample_range(values, confidence, resamples, seed):
    low, high = bootstrap_ci(values, confidence, resamples, rng=seed)
    sample = np.asarray(values)
    slack = 1e-9 * (1.0 + np.abs(sample).max())  # the resampled means' rounding
    assert sample.min() - slack <= low <= sample.mean() + slack
    assert sample.mean() - slack <= high <= sample.max() + slack
    assert bootstrap_ci(values, confidence, resamples, rng=seed) == (low, high)  # a seed fixes the interval


def _episodes(policy: str, scores: list[list[float]]) -> list[EpisodeResult]:
    """One result per (route, seed): route r's seeds score ``scores[r]``."""
    results = []
    for route_id, route_scores in enumerate(scores):
        for seed, score in enumerate(route_scores):
            metrics = {
                "driving_score": score,
                "driving_score_extended": score,
                "success": score > 50,
                "route_completion": 100.0,
                "efficiency": 90.0,
                "comfort": 80.0,
                "distance": 1000.0,
                "infractions": {"collision_vehicle": 0},
            }
            results.append(EpisodeResult("longest6", route_id, None, seed, policy, metrics))
    return results


SCORE = st.floats(min_value=0.0, max_value=100.0, allow_nan=False)


@PROPERTY
@given(
    routes=st.integers(min_value=1, max_value=8).flatmap(
        lambda n: st.lists(
            st.integers(min_value=1, max_value=3).flatmap(
                lambda seeds: st.tuples(
                    st.lists(SCORE, min_size=seeds, max_size=seeds), st.lists(SCORE, min_size=1, max_size=3)
                )
            ),
            min_size=n,
            max_size=n,
        )
    ),
    seed=st.integers(min_value=0, max_value=2**16),
)
def test_the_paired_difference_is_antisymmetric(routes, seed):
    scores_a = [a for a, _ in routes]
    scores_b = [b for _, b in routes]  # B may drive another number of seeds per route
    a, b = _episodes("a", scores_a), _episodes("b", scores_b)
    ab = paired_difference(a, b, resamples=500, rng=seed)
    ba = paired_difference(b, a, resamples=500, rng=seed)
    by_hand = np.mean([np.mean(sb) - np.mean(sa) for sa, sb in zip(scores_a, scores_b, strict=True)])
    assert ab.routes == ba.routes == len(routes)
    assert ab.mean == pytest.approx(by_hand, abs=1e-9) and ba.mean == -ab.mean
    assert ba.low == pytest.approx(-ab.high, abs=1e-9) and ba.high == pytest.approx(-ab.low, abs=1e-9)
    assert ab.low - 1e-9 <= ab.mean <= ab.high + 1e-9


# -- GAE ------------------------------------------------------------------------------------------------------
def _gae_by_loops(rewards, values, terminated, truncated, final_values, last_values, gamma, lam):
    """Per env, backwards over steps, in Python floats: what GAE means, nothing vectorized."""
    steps, envs = len(rewards), len(rewards[0])
    advantages = [[0.0] * envs for _ in range(steps)]
    for n in range(envs):
        following = 0.0  # the advantage of the step after, within the same episode
        for t in reversed(range(steps)):
            if terminated[t][n]:
                successor = 0.0
            elif truncated[t][n]:
                successor = final_values[t][n]
            else:
                successor = last_values[n] if t == steps - 1 else values[t + 1][n]
            delta = rewards[t][n] + gamma * successor - values[t][n]
            ended = terminated[t][n] or truncated[t][n]
            following = delta if ended else delta + gamma * lam * following
            advantages[t][n] = following
    return advantages


@PROPERTY
@given(
    shape=st.tuples(st.integers(min_value=1, max_value=20), st.integers(min_value=1, max_value=4)),
    gamma=st.floats(min_value=0.5, max_value=1.0),
    lam=st.floats(min_value=0.0, max_value=1.0),
    seed=st.integers(min_value=0, max_value=2**16),
    end_rate=st.floats(min_value=0.0, max_value=0.5),
)
def test_gae_equals_the_plain_loop_for_any_episode_ends(shape, gamma, lam, seed, end_rate):
    steps, envs = shape
    g = torch.Generator().manual_seed(seed)
    rewards, values, final_values = (torch.randn(steps, envs, generator=g, dtype=torch.float64) for _ in range(3))
    last_values = torch.randn(envs, generator=g, dtype=torch.float64)
    terminated = torch.rand(steps, envs, generator=g) < end_rate
    truncated = torch.rand(steps, envs, generator=g) < end_rate  # both flags at once: termination wins
    next_values = successor_values(values, last_values, truncated, final_values)
    advantages, returns = compute_gae(rewards, values, next_values, terminated, truncated, gamma, lam)
    expected = _gae_by_loops(
        rewards.tolist(),
        values.tolist(),
        terminated.tolist(),
        truncated.tolist(),
        final_values.tolist(),
        last_values.tolist(),
        gamma,
        lam,
    )
    torch.testing.assert_close(advantages, torch.tensor(expected, dtype=torch.float64), rtol=0, atol=1e-9)
    torch.testing.assert_close(returns, advantages + values, rtol=0, atol=0)
