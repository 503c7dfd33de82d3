"""Environments shipped with sb3_decil, their scripted experts, and their registration.

Every env id is registered with gymnasium by :func:`register_envs` (called on ``import
sb3_decil``) together with the expert that demonstrates it, so ``gymnasium.make(id)``,
:func:`make_expert` and ``sb3-decil collect --env id`` work the same for every env:

- ``sb3_decil/Intersection-v0``: the two-car Intersection task (:mod:`.intersection`);
- ``sb3_decil/MetaWorld-<task>`` for each MT50 task, e.g. ``sb3_decil/MetaWorld-drawer-close-v3``
  (needs the ``[metaworld]`` extra; :mod:`.metaworld`);
- ``sb3_decil/HighwayIntersection-v0``: highway-env's intersection with continuous actions
  (needs the ``[highway]`` extra; :mod:`.highway`, imported only when the env or its expert is
  made).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium

from sb3_decil.envs.experts import ScriptedExpert
from sb3_decil.envs.intersection import IntersectionEnv, IntersectionExpert
from sb3_decil.envs.metaworld import MT50_TASKS, metaworld_expert

INTERSECTION_ID = "sb3_decil/Intersection-v0"
METAWORLD_ID_PREFIX = "sb3_decil/MetaWorld-"
HIGHWAY_INTERSECTION_ID = "sb3_decil/HighwayIntersection-v0"

__all__ = [
    "ENVS",
    "HIGHWAY_INTERSECTION_ID",
    "INTERSECTION_ID",
    "EnvEntry",
    "IntersectionEnv",
    "IntersectionExpert",
    "ScriptedExpert",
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
    """

    make_expert: Callable[[], Any]
    successful_demos_only: bool = False


ENVS: dict[str, EnvEntry] = {}
"""Every env id registered by sb3_decil, with its expert."""


def register_env(env_id: str, entry_point: str, entry: EnvEntry, **gym_kwargs: Any) -> None:
    """Register ``env_id`` with gymnasium (idempotent) and record its expert in :data:`ENVS`."""
    if env_id not in gymnasium.registry:
        gymnasium.register(id=env_id, entry_point=entry_point, **gym_kwargs)
    ENVS[env_id] = entry


def metaworld_env_id(task: str) -> str:
    """``"drawer-close-v3"`` -> ``"sb3_decil/MetaWorld-drawer-close-v3"``."""
    return METAWORLD_ID_PREFIX + task


def make_expert(env_id: str) -> Any:
    """The scripted expert of a registered env id; ``ValueError`` naming the ids that have one."""
    if env_id not in ENVS:
        raise ValueError(
            f"no scripted expert for env {env_id!r}; sb3_decil ships experts for "
            f"{INTERSECTION_ID}, {HIGHWAY_INTERSECTION_ID} and {METAWORLD_ID_PREFIX}<task> "
            "(MT50 tasks)"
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
        EnvEntry(make_expert=IntersectionExpert),
    )
    for task in MT50_TASKS:
        register_env(
            metaworld_env_id(task),
            "sb3_decil.envs.metaworld:make_metaworld_env",
            EnvEntry(
                make_expert=functools.partial(metaworld_expert, task), successful_demos_only=True
            ),
            kwargs={"task": task},
            disable_env_checker=True,  # MetaWorld fails gymnasium's checks (float64, reset seeds)
        )
    register_env(
        HIGHWAY_INTERSECTION_ID,
        "sb3_decil.envs.highway:HighwayIntersectionEnv",
        EnvEntry(make_expert=highway_intersection_expert, successful_demos_only=True),
    )
