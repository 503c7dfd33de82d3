"""Environments shipped with sb3_decil, their scripted experts, and their registration.

Every env id is registered with gymnasium by :func:`register_envs` (called on ``import
sb3_decil``) together with the expert that demonstrates it, so ``gymnasium.make(id)``,
:func:`make_expert` and ``sb3-decil collect --env id`` work the same for every env:

- ``sb3_decil/Intersection-v0``: the two-car Intersection task (:mod:`.intersection`);
- ``sb3_decil/MetaWorld-<task>`` for each MT50 task, e.g. ``sb3_decil/MetaWorld-drawer-close-v3``
  (needs the ``[metaworld]`` extra; :mod:`.metaworld`), also registered under the CLI's short
  spelling ``metaworld/<task>`` (:func:`canonical_env_id` maps it back);
- ``sb3_decil/HighwayIntersection-v0``: highway-env's intersection with continuous actions
  (needs the ``[highway]`` extra; :mod:`.highway`, imported only when the env or its expert is
  made);
- gymnasium's own ``CartPole-v1`` (Discrete actions) gets an expert here too
  (:mod:`.cartpole`); gymnasium registers the env itself.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium

from sb3_decil.envs.cartpole import CARTPOLE_ID, CartPoleExpert
from sb3_decil.envs.experts import ScriptedExpert
from sb3_decil.envs.intersection import IntersectionEnv, IntersectionExpert, intersection_reward
from sb3_decil.envs.metaworld import METAWORLD_ID_PREFIX, MT50_TASKS, metaworld_expert
from sb3_decil.rewards import KnownReward, register_reward

INTERSECTION_ID = "sb3_decil/Intersection-v0"
"""The Intersection task ported from the Stable-BC paper (:mod:`sb3_decil.envs.intersection`)."""
METAWORLD_ALIAS_PREFIX = "metaworld/"
"""The short spelling of the MetaWorld ids (``metaworld/<task>`` is
``sb3_decil/MetaWorld-<task>``, a gymnasium id in namespace ``metaworld``, registered too)."""
HIGHWAY_INTERSECTION_ID = "sb3_decil/HighwayIntersection-v0"
"""highway-env's intersection with its scripted expert (needs the ``[highway]`` extra)."""

INTERSECTION_CASES = {"case 1": {}, "case 2": {"human": "self_centered"}}
"""The paper's Intersection cases 1 (as in the demos) and 2 (a human that ignores the robot);
case 3, ``{"start": "shifted"}``, starts the robot outside the demos' region."""

__all__ = [
    "CARTPOLE_ID",
    "ENVS",
    "HIGHWAY_INTERSECTION_ID",
    "INTERSECTION_CASES",
    "INTERSECTION_ID",
    "CartPoleExpert",
    "EnvEntry",
    "IntersectionEnv",
    "IntersectionExpert",
    "ScriptedExpert",
    "canonical_env_id",
    "make_expert",
    "metaworld_env_id",
    "register_env",
    "register_envs",
]


@dataclass(frozen=True)
class EnvEntry:
    """What sb3_decil knows about a registered env id.

    Attributes:
        make_expert: builds the env's scripted expert.
        successful_demos_only: demos keep only episodes where ``info["success"]`` was set.
        reward: the env's reward as a function of transitions, known by its name (what
            ``MOReL(reward=<name>)`` takes), or None.
        evaluation_cases: named test conditions, each the keyword arguments of
            ``gymnasium.make(env_id, **kwargs)`` (``{}``: the env as registered); ``sb3-decil
            demo`` reports one column per case, in this order.
    """

    make_expert: Callable[[], Any]
    successful_demos_only: bool = False
    reward: KnownReward | None = None
    evaluation_cases: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)


ENVS: dict[str, EnvEntry] = {}
"""Every env id registered by sb3_decil (and gymnasium's ``CartPole-v1``), with its expert."""


def register_env(env_id: str, entry_point: str, entry: EnvEntry, **gym_kwargs: Any) -> None:
    """Register ``env_id`` with gymnasium, record its expert in :data:`ENVS` and its known
    reward, if any, in :data:`sb3_decil.rewards.REWARD_FUNCTIONS`. Registering an id again with
    the same entry point updates its entry (a re-run cell); ValueError when the id is taken by
    another entry point."""
    registered = gymnasium.registry.get(env_id)
    if registered is None:
        gymnasium.register(id=env_id, entry_point=entry_point, **gym_kwargs)
    elif registered.entry_point != entry_point:
        raise ValueError(
            f"env id {env_id!r} is already registered, with entry point "
            f"{registered.entry_point!r} (not {entry_point!r}): give your env another id"
        )
    ENVS[env_id] = entry
    if entry.reward is not None:
        register_reward(entry.reward)


def metaworld_env_id(task: str) -> str:
    """``"drawer-close-v3"`` -> ``"sb3_decil/MetaWorld-drawer-close-v3"``."""
    return METAWORLD_ID_PREFIX + task


def canonical_env_id(env_id: str) -> str:
    """``"metaworld/<task>"`` -> ``"sb3_decil/MetaWorld-<task>"``; any other id as it is."""
    if env_id.startswith(METAWORLD_ALIAS_PREFIX):
        return metaworld_env_id(env_id[len(METAWORLD_ALIAS_PREFIX) :])
    return env_id


def make_expert(env_id: str) -> Any:
    """The scripted expert of a registered env id (``metaworld/<task>`` included);
    ``ValueError`` naming the ids that have one."""
    env_id = canonical_env_id(env_id)
    if env_id not in ENVS:
        raise ValueError(
            f"no scripted expert for env {env_id!r}; sb3_decil ships experts for "
            f"{INTERSECTION_ID}, {HIGHWAY_INTERSECTION_ID}, {CARTPOLE_ID} and "
            f"{METAWORLD_ID_PREFIX}<task> (MT50 tasks)"
        )
    return ENVS[env_id].make_expert()


def highway_intersection_expert() -> Any:
    """The scripted expert of :data:`HIGHWAY_INTERSECTION_ID` (imports highway-env)."""
    from sb3_decil.envs.highway import HighwayIntersectionExpert

    return HighwayIntersectionExpert()


def register_envs() -> None:
    """Register every env of sb3_decil (idempotent). Intersection truncates itself after its
    horizon, MetaWorld after 500 steps and HighwayIntersection after its duration, so no
    ``max_episode_steps`` is set."""
    register_env(
        INTERSECTION_ID,
        "sb3_decil.envs.intersection:IntersectionEnv",
        EnvEntry(
            make_expert=IntersectionExpert,
            reward=KnownReward("intersection", intersection_reward),
            evaluation_cases=INTERSECTION_CASES,
        ),
    )
    for task in MT50_TASKS:
        settings: dict[str, Any] = {
            "entry_point": "sb3_decil.envs.metaworld:make_metaworld_env",
            "kwargs": {"task": task},
            "disable_env_checker": True,  # MetaWorld fails gymnasium's checks (float64, seeds)
        }
        register_env(
            metaworld_env_id(task),
            entry=EnvEntry(
                make_expert=functools.partial(metaworld_expert, task), successful_demos_only=True
            ),
            **settings,
        )
        alias = METAWORLD_ALIAS_PREFIX + task  # the CLI's spelling, for gymnasium.make too
        if alias not in gymnasium.registry:
            gymnasium.register(id=alias, **settings)
    register_env(
        HIGHWAY_INTERSECTION_ID,
        "sb3_decil.envs.highway:HighwayIntersectionEnv",
        EnvEntry(make_expert=highway_intersection_expert, successful_demos_only=True),
    )
    # gymnasium registers CartPole-v1 itself: only its expert is recorded
    register_env(
        CARTPOLE_ID,
        "gymnasium.envs.classic_control.cartpole:CartPoleEnv",
        EnvEntry(make_expert=CartPoleExpert),
    )
