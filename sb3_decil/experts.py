"""Scripted demonstrators (experts) for the sb3_decil tasks."""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_decil.envs.intersection import ROBOT_GOAL, boltzmann_actions


class IntersectionExpert:
    """Boltzmann-rational robot demonstrator of the Intersection task.

    Given observations ``[x1, x2, y1, y2]`` it samples the robot displacement with
    :func:`~sb3_decil.envs.intersection.boltzmann_actions` (own position ``x``,
    other car ``y``, goal ``(10, 0)``), using its own ``np.random.Generator``.

    :param seed: seed of the expert's generator (``None``: fresh OS entropy).
    :param beta: inverse temperature.
    :param n_candidates: candidate displacements per decision.
    """

    def __init__(
        self, seed: int | None = None, beta: float = 20.0, n_candidates: int = 100
    ) -> None:
        self.beta = float(beta)
        self.n_candidates = int(n_candidates)
        self.rng = np.random.default_rng(seed)

    def seed(self, seed: int | None) -> None:
        """Reseed the expert's own random generator."""
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: Any) -> np.ndarray:
        """Sample actions: obs ``(4,)`` -> float32 ``(2,)``, obs ``(B, 4)`` -> float32 ``(B, 2)``."""
        arr = np.asarray(obs, dtype=np.float64)
        if arr.ndim not in (1, 2) or arr.shape[-1] != 4:
            raise ValueError(
                "IntersectionExpert expects observations of shape (4,) or (B, 4) "
                f"([robot x1, x2, human y1, y2]), got shape {arr.shape}"
            )
        batch = np.atleast_2d(arr)
        actions = boltzmann_actions(
            positions=batch[:, 0:2],
            others=batch[:, 2:4],
            goals=ROBOT_GOAL,
            rng=self.rng,
            beta=self.beta,
            n_candidates=self.n_candidates,
        ).astype(np.float32)
        return actions[0] if arr.ndim == 1 else actions

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """SB3-style ``predict``: returns ``(actions, None)``.

        ``deterministic`` is ignored: the expert is a stochastic (Boltzmann) policy by definition.
        """
        return self(observation), None
