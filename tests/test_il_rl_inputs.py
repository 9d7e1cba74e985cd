"""The IL batch that trains the waypoint queries is the input RL-time planning sees.

Pretrain mixes commentary and VQA supervision into the same samples that train the path and speed
heads. If the VQA question sat in the prompt (before the action queries), the queries would learn
features conditioned on text that RL never provides. This compares, for the same dataset samples,
the features pretrain's own batch gives the queries against what the RL policy computes from the env
observation alone.
"""

import numpy as np
import torch

from clear.data.shards import Sample
from clear.il.batches import make_batch, sample_observation
from clear.models.acting import FrozenVLAPolicy, PolicyConfig, build_actor_critic
from clear.models.policies import FEATURES
from clear.models.synthetic import synthetic_observation, tiny_random_vla

QUESTIONS = ["How far ahead is the next vehicle in the ego lane?", "Which lane is the ego vehicle in?"]


def _samples(n: int) -> list[Sample]:
    rng = np.random.default_rng(0)
    samples = []
    for i in range(n):
        obs = synthetic_observation(rng, i)
        samples.append(
            Sample(
                image=obs["image"],
                speed=float(obs["speed"][0]),
                target_points=obs["target_points"],
                command=obs["command"],
                speed_limit=float(obs["speed_limit"][0]),
                prompt=obs["prompt"],
                path=np.zeros((20, 2), np.float32),
                speed_waypoints=np.zeros((12, 2), np.float32),
                vehicles_future=np.full((8, 3, 2), np.nan, np.float32),
                commentary="Keep the lane.",
                question=QUESTIONS[i % 2],
                answer=f"The next vehicle is {10 * i} meters ahead.",
                route_id=0,
                step=i,
            )
        )
    return samples


def test_pretrain_batches_give_the_queries_the_rl_time_features():
    samples = _samples(4)
    texts = tuple(s.prompt for s in samples) + tuple(QUESTIONS) + tuple(s.answer for s in samples)
    vla, tokenizer = tiny_random_vla(seed=0, texts=texts)
    agent = build_actor_critic(PolicyConfig(hidden=16), vla.feature_dim, [5.0, 10.0, 15.0, 20.0], 8.0, (0.0, 30.0))
    policy = FrozenVLAPolicy(vla, tokenizer, agent, PolicyConfig(hidden=16), [5.0, 10.0, 15.0, 20.0])
    indices = [0, 1, 2, 3]  # even: commentary, odd: VQA (pretrain's mix), so both kinds are compared
    batch = make_batch(vla, tokenizer, samples, indices)
    assert (batch.labels != -100).any(axis=1).all()  # every sample carries language supervision
    with torch.no_grad():
        il = vla(batch)
        rl = policy.encode([sample_observation(s) for s in samples])
        plan = vla.plan([sample_observation(s) for s in samples], tokenizer)
    torch.testing.assert_close(il.h, rl[FEATURES], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(il.path, plan.path, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(il.speed, plan.speed, atol=1e-5, rtol=1e-5)
