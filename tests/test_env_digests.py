"""The simulator's behaviour, pinned: digests of whole episodes recorded on the plain highway-env path.

Recorded on main at 3c9ff98 (before any simulator speed-up): for each suite, two routes, the privileged
expert and a fixed random policy, reset seed 1000 + route, at most 120 policy steps, camera on. A change
that makes the env faster must leave every digest (observations with the camera image, rewards, end
flags, infos) and every step count as it is; a digest that moves is a behaviour change, to be explained,
never re-recorded to make the test pass.

Moved once, explained: issue #25 made LB2.0's DS the headline ``driving_score`` and gave the speeding
score its own name, ``driving_score_extended``. The 9 episodes that end within 120 steps carry the
summary in their last info: with its keys renamed back (driving_score_extended -> driving_score,
driving_score -> driving_score_lb20) every one of the 16 gives its digest recorded at 3c9ff98 exactly
(checked on the plain engine, which the fast one equals). LB2.0's route limits (``route_limits: lb20``)
end none of these episodes, so they move nothing; tests/test_leaderboard_protocol.py pins them.
"""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clear.envs import make_env
from clear.envs.behaviour_digest import episode_digest, expert_policy, random_policy

MAX_STEPS = 120
PROTOCOLS = {"train": "train", "validation": "train", "longest6": "leaderboard", "bench2drive": "leaderboard"}
# "suite/route/policy": (the first 16 hex digits of the episode's sha256, policy steps driven)
RECORDED = {
    "train/0/expert": ("40f43bedd8fd5263", 101),
    "train/0/random": ("9a12138b95c11840", 14),
    "train/7/expert": ("1f38847f0ab902d7", 118),
    "train/7/random": ("c35418be8883dd4f", 3),
    "validation/0/expert": ("601129d20e64259f", 120),
    "validation/0/random": ("18466704b7db0a16", 9),
    "validation/3/expert": ("7fe78cd47375fe52", 67),
    "validation/3/random": ("ea066c2342520fa1", 5),
    "longest6/0/expert": ("326d0a2510f817fa", 120),
    "longest6/0/random": ("5ce309eb5bb48d76", 120),
    "longest6/5/expert": ("03a3d2552e4051a9", 120),
    "longest6/5/random": ("9061a3d2cfe830e2", 120),
    "bench2drive/0/expert": ("a5124ef31942c26f", 112),
    "bench2drive/0/random": ("380d58ad49fa6c98", 120),
    "bench2drive/23/expert": ("d41d1f4206b9ca46", 57),
    "bench2drive/23/random": ("c644f4be1558d2bc", 120),
}


def _cases():
    return sorted({tuple(key.split("/")[:2]) for key in RECORDED})


@pytest.mark.parametrize("engine", ["plain", "fast"])  # highway-env as shipped; clear.envs.fast_highway
@pytest.mark.parametrize("suite, route", _cases())
def test_episodes_match_the_recorded_digests(suite, route, engine):
    env = make_env(suite=suite, protocol=PROTOCOLS[suite], highway={"engine": engine})
    for name in ("expert", "random"):
        policy = expert_policy if name == "expert" else random_policy(int(route))
        digest, steps = episode_digest(env, policy, route_id=int(route), seed=1000 + int(route), max_steps=MAX_STEPS)
        assert (digest[:16], steps) == RECORDED[f"{suite}/{route}/{name}"], f"{suite} route {route}, {name}, {engine}"
    assert type(env.road).__name__ == {"plain": "Road", "fast": "FastRoad"}[engine]  # the engine asked for


@pytest.mark.parametrize("suite, route", [("longest6", 2), ("bench2drive", 7)])
def test_the_camera_off_drives_the_same_episodes_and_only_blanks_the_image(suite, route):
    """The evaluation's expert row drives without drawing (``highway.camera`` off): rewards, end flags,
    infos and every other observation key are the camera-on ones; the image is black, of the same shape."""
    on = make_env(suite=suite, protocol=PROTOCOLS[suite])
    off = make_env(suite=suite, protocol=PROTOCOLS[suite], highway={"camera": False})
    run = {"route_id": route, "seed": 1000 + route, "max_steps": MAX_STEPS}
    without_images = episode_digest(off, expert_policy, **run, images=False)
    assert without_images == episode_digest(on, expert_policy, **run, images=False)
    assert episode_digest(off, expert_policy, **run) != episode_digest(on, expert_policy, **run)  # the images differ
    observation, _ = off.reset(seed=1, options={"route_id": route})
    assert off.observation_space.contains(observation) and not observation["image"].any()


def test_the_digest_sees_a_one_bit_change_and_rejects_what_it_cannot_hash():
    import hashlib

    import numpy as np

    from clear.envs.behaviour_digest import feed

    def digest(value):
        h = hashlib.sha256()
        feed(h, value)
        return h.hexdigest()

    x = np.float64(0.1)
    assert digest({"r": x}) != digest({"r": np.nextafter(x, 1.0)})  # one ulp
    assert len({digest(v) for v in (1, 1.0, True, "1", [1], None)}) == 6
    image = np.zeros((2, 2, 3), np.uint8)
    flipped = image.copy()
    flipped[1, 1, 2] = 1
    assert digest(image) != digest(flipped)
    assert digest({"a": 1, "b": 2}) == digest({"b": 2, "a": 1})  # key order does not matter
    with pytest.raises(TypeError, match="cannot hash a object"):
        digest(object())


def test_an_unknown_engine_is_refused_naming_its_key():
    from clear.config import ConfigError
    from clear.envs import make_env_config

    with pytest.raises(ConfigError, match=r"config key 'highway.engine': must be one of fast, plain, got 'turbo'"):
        make_env_config(highway={"engine": "turbo"})


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-15, 15), st.floats(-6, 6), st.floats(-3.2, 3.2), st.floats(-5, 40)
        ),  # x, y, heading, speed
        min_size=2,
        max_size=8,
    ),
    st.sampled_from([0.1, 0.2]),
)
def test_the_collision_prefilter_keeps_every_pair_highway_env_would_examine(vehicles, dt):
    """A pair FastRoad.step skips must be one whose _is_colliding returns "no contact" at its first line."""
    import numpy as np
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    from clear.envs.fast_highway import _maybe_touching

    road = Road(RoadNetwork.straight_road_network(2))
    cars = [Vehicle(road, np.array([x, y]), heading, speed) for x, y, heading, speed in vehicles]
    near = _maybe_touching(cars, dt)
    for i, car in enumerate(cars):
        for j in range(i + 1, len(cars)):
            if not near[i, j]:
                intersecting, will_intersect, transition = car._is_colliding(cars[j], dt)
                assert not intersecting and not will_intersect and not np.any(transition), (i, j)
