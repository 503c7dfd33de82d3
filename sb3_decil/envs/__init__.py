"""Environments shipped with sb3_decil."""

from __future__ import annotations

import gymnasium

from sb3_decil.envs.intersection import IntersectionEnv

INTERSECTION_ID = "sb3_decil/Intersection-v0"

__all__ = ["INTERSECTION_ID", "IntersectionEnv", "register_envs"]


def register_envs() -> None:
    """Register ``sb3_decil/Intersection-v0`` with gymnasium (idempotent).

    No ``max_episode_steps`` is set: the environment truncates itself after ``horizon`` steps.
    """
    if INTERSECTION_ID not in gymnasium.registry:
        gymnasium.register(
            id=INTERSECTION_ID,
            entry_point="sb3_decil.envs.intersection:IntersectionEnv",
        )
