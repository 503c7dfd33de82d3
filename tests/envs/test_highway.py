"""HighwayIntersection: highway-env's intersection with continuous actions, and its expert."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

pytest.importorskip("highway_env")

from highway_env.road.regulation import RegulatedRoad  # noqa: E402

from sb3_decil import BC, Demos, collect_demos, make_expert  # noqa: E402
from sb3_decil.envs import ENVS, HIGHWAY_INTERSECTION_ID  # noqa: E402
from sb3_decil.envs.highway import (  # noqa: E402
    DEFAULT_CONFIG,
    FEATURES,
    ConflictCachingRoad,
    HighwayIntersectionEnv,
    HighwayIntersectionExpert,
)

N_FEATURES = len(FEATURES)


def _rollout(env: gym.Env, policy, seed: int | None) -> dict[str, list]:
    """One episode of ``policy`` (obs -> action): observations, rewards and infos."""
    observation, info = env.reset(seed=seed)
    trace = {"observations": [observation], "rewards": [], "infos": [info]}
    done = False
    while not done:
        observation, reward, terminated, truncated, info = env.step(policy(observation))
        done = terminated or truncated
        trace["observations"].append(observation)
        trace["rewards"].append(reward)
        trace["infos"].append(info)
    return trace


class RandomPolicy:
    """Uniform actions in [-1, 1]^2 from its own seeded generator."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=2).astype(np.float32)


def test_registered_with_a_successful_demos_expert_and_passes_check_env():
    assert ENVS[HIGHWAY_INTERSECTION_ID].successful_demos_only
    assert isinstance(make_expert(HIGHWAY_INTERSECTION_ID), HighwayIntersectionExpert)
    env = gym.make(HIGHWAY_INTERSECTION_ID)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    assert [str(w.message) for w in caught] == []
    space = env.observation_space
    assert space.shape == (N_FEATURES * DEFAULT_CONFIG["vehicles_count"],)
    assert space.dtype == np.float32 and np.all(np.isfinite(space.low) & np.isfinite(space.high))
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)


def test_seeded_resets_repeat_the_episode():
    first, second = HighwayIntersectionEnv(), HighwayIntersectionEnv()
    a = _rollout(first, RandomPolicy(0), seed=7)
    _rollout(first, RandomPolicy(1), seed=None)  # something else in between
    b = _rollout(second, RandomPolicy(0), seed=7)
    c = _rollout(first, RandomPolicy(0), seed=7)
    for other in (b, c):
        np.testing.assert_array_equal(np.array(a["observations"]), np.array(other["observations"]))
        assert a["rewards"] == other["rewards"] and a["infos"] == other["infos"]
    d = _rollout(first, RandomPolicy(0), seed=8)
    assert not np.array_equal(a["observations"][0], d["observations"][0])


def test_observation_is_the_ego_then_the_nearest_vehicles():
    env = HighwayIntersectionEnv()
    observation, info = env.reset(seed=3)
    rows = observation.reshape(-1, N_FEATURES)
    ego = env._sim.vehicle
    np.testing.assert_allclose(
        rows[0], [1, *ego.position, *ego.velocity, *ego.direction], atol=1e-5
    )
    present = rows[1:, 0] == 1
    distances = np.linalg.norm(rows[1:, 1:3][present] - ego.position, axis=1)
    assert present.sum() >= 3 and np.all(np.diff(distances) >= -1e-4)
    assert set(info) == {"crashed", "arrived", "success", "speed"}


def test_conflict_cache_finds_the_conflicts_of_highway_envs_rule():
    env = HighwayIntersectionEnv()
    policy = RandomPolicy(0)
    checked = conflicts = 0
    for seed in range(2):
        env.reset(seed=seed)
        for _ in range(12):
            env.step(policy(None))
            road = env._sim.road
            assert isinstance(road, ConflictCachingRoad)
            road._trajectories = {
                id(v): v.predict_trajectory_constant_speed(np.arange(0.25, 3.0, 0.25))
                for v in road.vehicles
            }
            for i, first in enumerate(road.vehicles):
                for second in road.vehicles[i + 1 :]:
                    expected = bool(RegulatedRoad.is_conflict_possible(first, second))
                    assert road.is_conflict_possible(first, second) == expected
                    checked += 1
                    conflicts += expected
            del road._trajectories
    assert checked > 300 and conflicts > 0


def test_expert_beats_a_random_policy_on_20_episodes():
    env = HighwayIntersectionEnv()
    expert, random_policy = HighwayIntersectionExpert(), RandomPolicy(0)
    expert_outcomes = [_rollout(env, expert, seed)["infos"][-1] for seed in range(20)]
    random_outcomes = [_rollout(env, random_policy, seed)["infos"][-1] for seed in range(2)]
    expert_success = np.mean([info["success"] for info in expert_outcomes])
    random_success = np.mean([info["success"] for info in random_outcomes])
    assert expert_success >= 0.7  # 0.85 on these seeds
    assert expert_success >= random_success + 0.4
    assert np.mean([info["crashed"] for info in expert_outcomes]) <= 0.1


def _off_route_distance(expert: HighwayIntersectionExpert, observations: list) -> float:
    """Mean distance [m] of the ego from the centre line of its route over an episode."""
    positions = np.array(observations)[:, 1:3].astype(np.float64)
    return float(np.mean([min(lane.distance(p) for lane in expert.lanes) for p in positions]))


def test_bc_on_a_few_expert_demos_beats_a_random_policy():
    expert = HighwayIntersectionExpert()
    demos = collect_demos(
        lambda seed: gym.make(HIGHWAY_INTERSECTION_ID), expert, 3, seed=0, only_successful=True
    )
    assert isinstance(demos, Demos) and demos.n_episodes == 3
    env = HighwayIntersectionEnv()
    policy = BC(env.observation_space, env.action_space, seed=0)
    policy.learn_from_demos(demos, n_epochs=300)
    bc = [_rollout(env, lambda obs: policy.predict(obs)[0], seed) for seed in (500, 501, 502)]
    random = [_rollout(env, RandomPolicy(1), seed) for seed in (500, 501, 502)]
    bc_off_route = np.mean([_off_route_distance(expert, t["observations"]) for t in bc])
    random_off_route = np.mean([_off_route_distance(expert, t["observations"]) for t in random])
    assert bc_off_route < 0.6 * random_off_route  # measured 7.8 m against 21.0 m
    assert sum(t["infos"][-1]["success"] for t in bc) >= sum(
        t["infos"][-1]["success"] for t in random
    )


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"vehicle_count": 5}, "unknown HighwayIntersectionEnv config key 'vehicle_count'"),
        ({"policy_frequency": 0}, "'policy_frequency' must be a positive integer"),
        ({"simulation_frequency": 12}, "'simulation_frequency' must be a multiple"),
        ({"duration": -1.0}, "'duration' must be a positive number"),
        ({"spawn_probability": 1.5}, r"'spawn_probability' must be in \[0, 1\]"),
        ({"destination": "o4"}, "'destination' must be one of"),
        ({"initial_vehicle_count": 1}, "'initial_vehicle_count' must be an integer >= 2"),
        (3, "config must be a dict of DEFAULT_CONFIG keys, got int"),
    ],
)
def test_bad_config_raises_a_named_error(config, message):
    with pytest.raises(ValueError, match=message):
        gym.make(HIGHWAY_INTERSECTION_ID, config=config)
    with pytest.raises(ValueError, match=message):
        HighwayIntersectionExpert(config)


def test_bad_actions_and_options_raise_named_errors():
    env = HighwayIntersectionEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be 2 finite numbers"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="action must be 2 finite numbers"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="takes no options"):
        env.reset(options={"config": {}})
    with pytest.raises(ValueError, match=r"render_mode must be None or one of \['rgb_array'\]"):
        HighwayIntersectionEnv(render_mode="human")


def test_sb3_decil_imports_without_highway_env_and_names_the_extra():
    code = (
        "import sys\n"
        "sys.modules['highway_env'] = None  # as if highway-env were not installed\n"
        "import gymnasium as gym\n"
        "import sb3_decil\n"
        "from sb3_decil.envs import HIGHWAY_INTERSECTION_ID\n"
        "assert HIGHWAY_INTERSECTION_ID in gym.registry\n"
        "try:\n"
        "    gym.make(HIGHWAY_INTERSECTION_ID)\n"
        "except ImportError as error:\n"
        "    print(error)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert 'pip install -e ".[highway]"' in done.stdout
    assert 'pip install "highway-env==1.12.1"' in done.stdout
