"""Two-car Intersection task (port of the Stable-BC ``sim-intersection`` setup).

A robot car at position ``x`` (goal ``(10, 0)``) and a human car at position
``y`` (goal ``(0, 10)``) move in the plane; each step both cars are displaced
by their action (velocity x dt with dt = 1, at most unit length). Both cars are
driven by a Boltzmann-rational demonstrator that scores 100 random candidate
displacements by "progress towards my goal" minus "progress away from the other
car" and samples one with probability proportional to ``exp(-beta * cost)``.

All positions and actions are in the same (dimensionless) length unit.

Test cases of the paper:

* case 1 (``human="boltzmann", start="default"``): same as the demonstrations;
* case 2 (``human="self_centered"``): the human only heads to its goal and
  ignores the robot;
* case 3 (``start="shifted"``): robot starts outside the training region.

The episode return equals ``-sum_t C_t`` (the paper's table metric), with
``C_t`` from :func:`intersection_step_cost`.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_decil.envs.experts import ScriptedExpert

ROBOT_GOAL = np.array([10.0, 0.0])
HUMAN_GOAL = np.array([0.0, 10.0])
AVOID_WEIGHT = 0.75

HUMAN_MODELS = ("boltzmann", "self_centered")
START_MODES = ("default", "shifted")


def _as_points(a: Any, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise ValueError(f"{name} must have last dimension 2, got shape {arr.shape}")
    return arr


def _rows(a: np.ndarray, n_rows: int, name: str) -> np.ndarray:
    # (2,) -> (1, 2) (broadcast against the batch); (B, 2) must match the batch size.
    if a.ndim == 1:
        return a[None]
    if a.ndim != 2 or a.shape[0] not in (1, n_rows):
        raise ValueError(f"{name} must have shape (2,) or ({n_rows}, 2), got {a.shape}")
    return a


def boltzmann_actions(
    positions: np.ndarray,
    others: np.ndarray | None,
    goals: np.ndarray,
    rng: np.random.Generator,
    beta: float = 20.0,
    n_candidates: int = 100,
    avoid_weight: float = AVOID_WEIGHT,
) -> np.ndarray:
    """Sample one Boltzmann-rational displacement per row (fully vectorized).

    For each row ``b``, ``n_candidates`` displacements ``u ~ U([-1, 1]^2)`` are
    drawn, each projected onto the unit disk if ``||u|| > 1``, and scored with

        C(u) = (||x + u - g|| - ||x - g||) + avoid_weight * (||x - o|| - ||x + u - o||)

    One candidate is then sampled with probability ``∝ exp(-beta * C(u))``.

    :param positions: own positions ``x``, shape ``(B, 2)`` (or ``(2,)``).
    :param others: the other car's positions ``o``, shape ``(B, 2)`` or ``(2,)``;
        ``None`` (or ``avoid_weight=0``) gives the goal-only ("self-centered") agent.
    :param goals: goals ``g``, shape ``(B, 2)`` or ``(2,)`` (broadcast).
    :param rng: random generator used for the candidates and the choice.
    :param beta: inverse temperature (rationality).
    :param n_candidates: number of candidate displacements per row.
    :param avoid_weight: weight of the collision-avoidance term.
    :return: sampled displacements, float64 array of shape ``(B, 2)`` (``(2,)``
        for a 1-D ``positions``), each of norm <= 1.
    """
    x = _as_points(positions, "positions")
    single = x.ndim == 1
    if x.ndim > 2:
        raise ValueError(f"positions must have shape (B, 2) or (2,), got {x.shape}")
    if n_candidates < 1:
        raise ValueError(f"n_candidates must be >= 1, got {n_candidates}")
    n_rows = 1 if single else x.shape[0]

    def as_complex(points: Any, name: str) -> np.ndarray:
        # (2,) or (B, 2) float points -> (1, 1) or (B, 1) complex x1 + i*x2 (broadcasts over N).
        rows = _rows(_as_points(points, name), n_rows, name)
        return np.ascontiguousarray(rows).view(np.complex128)

    # Candidates (B, N) as complex numbers ux + i*uy, projected onto the unit disk
    # (u / max(|u|, 1) leaves candidates inside the disk unchanged).
    u = rng.uniform(-1.0, 1.0, size=(n_rows, n_candidates, 2)).view(np.complex128)[..., 0]
    u /= np.maximum(np.abs(u), 1.0)
    next_positions = u + as_complex(x, "positions")
    # Terms that do not depend on u (||x - g||, ||x - o||) cancel in the softmax: dropped.
    logits = np.abs(next_positions - as_complex(goals, "goals"))
    if others is not None and avoid_weight != 0.0:
        logits -= avoid_weight * np.abs(next_positions - as_complex(others, "others"))

    # Numerically stable softmax of -beta * cost, then inverse-CDF sampling per row.
    logits *= -beta
    logits -= logits.max(axis=1, keepdims=True)
    cdf = np.exp(logits, out=logits).cumsum(axis=1)
    threshold = rng.random((n_rows, 1)) * cdf[:, -1:]
    idx = (cdf <= threshold).sum(axis=1)
    np.minimum(idx, n_candidates - 1, out=idx)
    out = u[np.arange(n_rows), idx].view(np.float64).reshape(n_rows, 2)
    return out[0] if single else out


def intersection_step_cost(
    x: np.ndarray, u: np.ndarray, y: np.ndarray, goal: np.ndarray = ROBOT_GOAL
) -> np.ndarray:
    """Per-step cost of the robot, vectorized over leading batch dimensions.

    ``C = ||x + u - g|| - ||x - g|| + 0.75 * (||x - y|| - ||x + u - y||)``

    :param x: robot positions, shape ``(..., 2)``.
    :param u: robot displacements (already clipped to unit norm), shape ``(..., 2)``.
    :param y: human positions, shape ``(..., 2)``.
    :param goal: robot goal, shape ``(..., 2)`` or ``(2,)``.
    :return: costs of shape ``(...)`` (float64; a 0-d array for single points).
    """
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    nxt = x + u
    goal_term = np.linalg.norm(nxt - g, axis=-1) - np.linalg.norm(x - g, axis=-1)
    avoid_term = np.linalg.norm(x - y, axis=-1) - np.linalg.norm(nxt - y, axis=-1)
    return goal_term + AVOID_WEIGHT * avoid_term


def _scalar_step_cost(x: np.ndarray, u: np.ndarray, y: np.ndarray, goal: np.ndarray) -> float:
    """:func:`intersection_step_cost` for single (2,) points with Python floats (fast path)."""
    nx, ny = x[0] + u[0], x[1] + u[1]
    goal_term = math.hypot(nx - goal[0], ny - goal[1]) - math.hypot(x[0] - goal[0], x[1] - goal[1])
    avoid_term = math.hypot(x[0] - y[0], x[1] - y[1]) - math.hypot(nx - y[0], ny - y[1])
    return float(goal_term + AVOID_WEIGHT * avoid_term)


def clip_to_unit_norm(u: np.ndarray) -> np.ndarray:
    """Rescale displacements of norm > 1 to unit norm (shape ``(..., 2)``)."""
    u = np.asarray(u, dtype=np.float64)
    norms = np.linalg.norm(u, axis=-1, keepdims=True)
    return np.where(norms > 1.0, u / np.maximum(norms, 1e-12), u)


def intersection_reward(
    observations: np.ndarray, actions: np.ndarray, next_observations: np.ndarray
) -> np.ndarray:
    """The env's reward ``-intersection_step_cost(x, u, y)`` for (B, 4) observations
    ``[x1, x2, y1, y2]`` and (B, 2) actions, clipped to unit norm as the env does (a
    :data:`sb3_decil.rewards.RewardFunction`; ``next_observations`` unused)."""
    observations = np.asarray(observations, dtype=np.float64)
    u = clip_to_unit_norm(actions)
    return -intersection_step_cost(observations[..., :2], u, observations[..., 2:4])


def intersection_spaces() -> tuple[spaces.Box, spaces.Box]:
    """(observation space ``[x1, x2, y1, y2]`` unbounded, action space [-1, 1]^2), float32."""
    return (
        spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32),
        spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32),
    )


class IntersectionEnv(gym.Env):
    """Robot-vs-human Intersection environment.

    * Observation: ``[x1, x2, y1, y2]`` (robot position, human position), float32, shape ``(4,)``.
    * Action: robot displacement ``u``, shape ``(2,)``; any finite value is accepted and
      rescaled to unit norm if ``||u|| > 1``.
    * Reward: ``-intersection_step_cost(x, u, y, (10, 0))`` on the pre-update states.
    * Episode: ``horizon`` steps (default 20), then ``truncated=True``; never terminated.

    :param human: ``"boltzmann"`` (avoids the robot, cases 1/3) or ``"self_centered"``
        (goal-only human, case 2).
    :param start: ``"default"`` (robot start ``U([-10,0]x[-10,10])``) or ``"shifted"``
        (case 3: ``U([-10,0]x[10,15])`` or ``U([-10,0]x[-15,-10])`` w.p. 1/2).
    :param horizon: number of steps per episode.
    :param beta: human demonstrator inverse temperature.
    :param n_candidates: human demonstrator candidates per decision.
    :param render_mode: ``None`` or ``"rgb_array"`` (top view, ``(200, 200, 3)`` uint8).

    ``reset(options=...)`` optionally accepts ``{"robot_position": (2,), "human_position": (2,)}``
    to override the sampled start states (the RNG is consumed identically either way).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        human: str = "boltzmann",
        start: str = "default",
        horizon: int = 20,
        beta: float = 20.0,
        n_candidates: int = 100,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.render_mode = render_mode
        _check_human(human)
        if start not in START_MODES:
            raise ValueError(f"start must be one of {START_MODES}, got {start!r}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        if int(n_candidates) != n_candidates or n_candidates < 1:
            raise ValueError(f"n_candidates must be a positive integer, got {n_candidates!r}")
        self.human = human
        self.start = start
        self.horizon = int(horizon)
        self.beta = float(beta)
        self.n_candidates = int(n_candidates)
        self.robot_goal = ROBOT_GOAL.copy()
        self.human_goal = HUMAN_GOAL.copy()
        self.observation_space, self.action_space = intersection_spaces()
        self._x: np.ndarray | None = None
        self._y: np.ndarray | None = None
        self._t = 0

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._x, self._y]).astype(np.float32)

    def _sample_robot_start(self) -> np.ndarray:
        rng = self.np_random
        if self.start == "default":
            return np.array([rng.uniform(-10.0, 0.0), rng.uniform(-10.0, 10.0)])
        x1 = rng.uniform(-10.0, 0.0)
        if rng.random() < 0.5:
            x2 = rng.uniform(10.0, 15.0)
        else:
            x2 = rng.uniform(-15.0, -10.0)
        return np.array([x1, x2])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Sample new start states; returns ``(obs (4,) float32, info dict)``."""
        super().reset(seed=seed)
        x0 = self._sample_robot_start()
        y0 = np.array([self.np_random.uniform(-10.0, 10.0), self.np_random.uniform(-10.0, 0.0)])
        options = options or {}
        unknown = set(options) - {"robot_position", "human_position"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; allowed: robot_position, human_position"
            )
        if "robot_position" in options:
            x0 = _as_points(options["robot_position"], "robot_position").reshape(2).copy()
        if "human_position" in options:
            y0 = _as_points(options["human_position"], "human_position").reshape(2).copy()
        self._x, self._y, self._t = x0, y0, 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance both cars one step; returns ``(obs, reward, terminated, truncated, info)``.

        ``info["cost"]`` is the step cost (= -reward), ``info["human_action"]`` the human's
        displacement (2,) and ``info["robot_action"]`` the unit-norm-clipped robot displacement.
        """
        if self._x is None or self._y is None:  # (reset sets both)
            raise RuntimeError("call reset() before step()")
        if self._t >= self.horizon:
            raise RuntimeError("episode is over (truncated); call reset()")
        u = np.asarray(action, dtype=np.float64)
        if u.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {u.shape}")
        if not (math.isfinite(u[0]) and math.isfinite(u[1])):
            raise ValueError(f"action must be finite, got {u}")
        norm = math.hypot(u[0], u[1])
        if norm > 1.0:
            u = u / norm
        x, y = self._x, self._y

        # Human decision from the pre-update states; the self-centered human ignores the robot.
        other = x[None] if self.human == "boltzmann" else None
        u_h = boltzmann_actions(
            y[None],
            other,
            self.human_goal,
            self.np_random,
            beta=self.beta,
            n_candidates=self.n_candidates,
        )[0]
        cost = _scalar_step_cost(x, u, y, self.robot_goal)

        self._x = x + u
        self._y = y + u_h
        self._t += 1
        truncated = self._t >= self.horizon
        info = {"cost": cost, "human_action": u_h.copy(), "robot_action": u.copy()}
        return self._obs(), -cost, False, truncated, info

    def render(self) -> np.ndarray | None:
        """Top view of the square ``[-20, 20]^2`` as a ``(200, 200, 3)`` uint8 image
        (robot blue, human red, goals as light squares); ``None`` unless ``render_mode="rgb_array"``."""
        if self.render_mode != "rgb_array":
            return None
        size, half = 200, 20.0
        img = np.full((size, size, 3), 255, dtype=np.uint8)

        def paint(p: np.ndarray, color: tuple[int, int, int], r: int) -> None:
            col = int(round((p[0] + half) / (2 * half) * (size - 1)))
            row = int(round((half - p[1]) / (2 * half) * (size - 1)))
            img[max(row - r, 0) : max(row + r + 1, 0), max(col - r, 0) : max(col + r + 1, 0)] = (
                color
            )

        paint(self.robot_goal, (170, 200, 255), 4)
        paint(self.human_goal, (255, 190, 190), 4)
        if self._x is not None and self._y is not None:
            paint(self._x, (30, 60, 220), 3)
            paint(self._y, (220, 40, 40), 3)
        return img


def _check_human(human: str) -> None:
    if human not in HUMAN_MODELS:
        raise ValueError(f"human must be one of {HUMAN_MODELS}, got {human!r}")


class IntersectionExpert(ScriptedExpert):
    """Boltzmann-rational robot demonstrator of the Intersection task.

    Given observations ``[x1, x2, y1, y2]`` it samples the robot displacement with
    :func:`boltzmann_actions` (own position ``x``, other car ``y``, goal ``(10, 0)``), using
    its own ``np.random.Generator``.

    Args:
        seed: seed of the expert's generator (None: fresh OS entropy).
        beta: inverse temperature (the demonstrator of the paper: 20).
        n_candidates: candidate displacements per decision (the paper: 100).
    """

    def __init__(
        self, seed: int | None = None, beta: float = 20.0, n_candidates: int = 100
    ) -> None:
        super().__init__(*intersection_spaces())
        self.beta = float(beta)
        self.n_candidates = int(n_candidates)
        self.rng = np.random.default_rng(seed)

    def seed(self, seed: int | None) -> None:
        """Reseed the expert's own random generator."""
        self.rng = np.random.default_rng(seed)

    def act(self, observations: np.ndarray) -> np.ndarray:
        return boltzmann_actions(
            positions=observations[:, 0:2],
            others=observations[:, 2:4],
            goals=ROBOT_GOAL,
            rng=self.rng,
            beta=self.beta,
            n_candidates=self.n_candidates,
        ).astype(np.float32)
