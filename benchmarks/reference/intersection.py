"""The Intersection demonstrator written like the original code: one car and one candidate
displacement at a time, ``np.linalg.norm`` per term.

Same distribution as ``boltzmann_actions`` of :mod:`sb3_decil.envs.intersection` and
``rollout_demonstrators`` of :mod:`benchmarks.intersection_speed`, and the same draws from the
same generator (``tests/envs/test_intersection.py``,
``tests/benchmarks/test_intersection_speed.py``); the speed baseline of ``python -m
benchmarks.intersection_speed``."""

from __future__ import annotations

import numpy as np

from sb3_decil.envs.intersection import AVOID_WEIGHT, HUMAN_GOAL, HUMAN_MODELS, ROBOT_GOAL


def reference_boltzmann_action(
    x: np.ndarray,
    o: np.ndarray | None,
    g: np.ndarray,
    rng: np.random.Generator,
    beta: float = 20.0,
    n_candidates: int = 100,
    avoid_weight: float = AVOID_WEIGHT,
) -> np.ndarray:
    """One Boltzmann decision of the car at ``x`` (other car ``o``, None to ignore it; goal
    ``g``), as ``boltzmann_actions`` with one row. Inputs have shape ``(2,)``; returns ``(2,)``."""
    x = np.asarray(x, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    use_other = o is not None and avoid_weight != 0.0
    if use_other:
        o = np.asarray(o, dtype=np.float64)
    candidates = rng.uniform(-1.0, 1.0, size=(n_candidates, 2))
    costs = []
    for u in candidates:
        if np.linalg.norm(u) > 1.0:
            u /= np.linalg.norm(u)  # in place, as in the original code
        cost = np.linalg.norm(x + u - g) - np.linalg.norm(x - g)
        if use_other:
            cost += avoid_weight * (np.linalg.norm(x - o) - np.linalg.norm(x + u - o))
        costs.append(cost)
    logits = -beta * np.array(costs)
    p = np.exp(logits - logits.max())
    p /= p.sum()
    idx = rng.choice(n_candidates, p=p)
    return candidates[idx].copy()


def reference_rollout_demonstrators(
    x0: np.ndarray,
    y0: np.ndarray,
    rng: np.random.Generator,
    horizon: int = 20,
    human: str = "boltzmann",
    beta: float = 20.0,
    n_candidates: int = 100,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rollout_demonstrators`` episode by episode and step by step with
    :func:`reference_boltzmann_action`: (states ``(B, horizon + 1, 4)``, robot actions and human
    actions ``(B, horizon, 2)``) for starts ``x0``, ``y0`` of shape ``(B, 2)`` or ``(2,)``."""
    if human not in HUMAN_MODELS:
        raise ValueError(f"human must be one of {HUMAN_MODELS}, got {human!r}")
    episodes = []
    for x, y in zip(np.array(x0, float, ndmin=2), np.array(y0, float, ndmin=2), strict=True):
        states, robot, hum = [], [], []
        for _ in range(horizon):
            u = reference_boltzmann_action(x, y, ROBOT_GOAL, rng, beta, n_candidates)
            o = None if human == "self_centered" else x
            u_h = reference_boltzmann_action(y, o, HUMAN_GOAL, rng, beta, n_candidates)
            states.append(np.concatenate([x, y]))
            robot.append(u)
            hum.append(u_h)
            x, y = x + u, y + u_h
        states.append(np.concatenate([x, y]))
        episodes.append((states, robot, hum))
    states, robot, hum = (np.array(part) for part in zip(*episodes, strict=True))
    return states, robot, hum
