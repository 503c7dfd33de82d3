"""Fixtures shared by the test suite: Intersection demos and policies trained once per session."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import pytest
import torch

from sb3_decil import Demos, ImitationPolicy, IntersectionExpert
from sb3_decil.envs import INTERSECTION_ID
from tests.helpers import INTERSECTION_EPOCHS, INTERSECTION_NETWORK, POLICY_FACTORIES

# One intra-op thread: these networks are small, and with 2 OpenMP threads on a 2-core machine
# any other busy process makes every step spin-wait (measured: 230 ms instead of 11 ms).
torch.set_num_threads(1)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Under ``pytest -n N --dist loadgroup`` (``make test``), keep each test file on one
    worker, so that its module and session fixtures (trained policies, demos) are built once,
    and every test of the session's smoke reproduction (``quick_reproduction``) on one. That
    group, the longest (minutes), is collected first so that a worker starts it at once."""
    reproduction = set()
    for item in items:
        uses_reproduction = "quick_reproduction" in getattr(item, "fixturenames", ())
        group = "reproduction" if uses_reproduction else item.path.stem
        item.add_marker(pytest.mark.xdist_group(group))
        if uses_reproduction:
            reproduction.add(item.nodeid)
    items.sort(key=lambda item: item.nodeid not in reproduction)  # stable: order kept otherwise


@pytest.fixture(scope="session")
def intersection_env() -> gym.Env:
    return gym.make(INTERSECTION_ID)


@pytest.fixture(scope="session")
def intersection_demos(intersection_env) -> Demos:
    """10 expert episodes, seeds 0..9."""
    return Demos.collect(intersection_env, IntersectionExpert(), n_episodes=10, seed=0)


_trained: dict[str, ImitationPolicy] = {}


@pytest.fixture(scope="session")
def trained_policy(intersection_env, intersection_demos) -> Callable[[str], ImitationPolicy]:
    """``trained_policy(name)``: the named policy with the authors' Intersection networks,
    trained once on the 10 demos (seed 0) for :data:`INTERSECTION_EPOCHS` epochs (MOReL: its
    default budget, which also sizes its model fit) and cached for the whole session."""

    def get(name: str) -> ImitationPolicy:
        if name not in _trained:
            policy = POLICY_FACTORIES[name](
                intersection_env.observation_space,
                intersection_env.action_space,
                seed=0,
                **INTERSECTION_NETWORK,
            )
            epochs = None if name == "MOReL" else INTERSECTION_EPOCHS
            policy.learn_from_demos(intersection_demos, n_epochs=epochs)
            _trained[name] = policy
        return _trained[name]

    return get
