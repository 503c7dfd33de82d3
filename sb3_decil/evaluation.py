"""Evaluation of any SB3-style predictor (``predict(obs, state, episode_start, deterministic)``)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_decil.checkpoint import check_spaces_match


@dataclass(frozen=True)
class EvalResult:
    """Episode returns of one evaluation; ``sem`` is the standard error of the mean."""

    returns: np.ndarray

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def sem(self) -> float:
        n = len(self.returns)
        return float(np.std(self.returns, ddof=1) / np.sqrt(n)) if n > 1 else float("nan")

    def __str__(self) -> str:
        return f"{self.mean:.2f} ± {self.sem:.2f} (n={len(self.returns)})"


def make_vec_env(make_env: Callable[[], gym.Env], n_envs: int) -> DummyVecEnv:
    """A DummyVecEnv of ``n_envs`` Monitor-wrapped envs that write no files."""
    return DummyVecEnv([lambda: Monitor(make_env()) for _ in range(n_envs)])


def evaluate(
    policy: Any,
    make_env: Callable[[], gym.Env] | str,
    n_episodes: int = 100,
    seed: int = 0,
    n_envs: int = 10,
    deterministic: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> EvalResult:
    """Mean return of ``policy`` over ``n_episodes`` seeded episodes, run ``n_envs`` at a time.

    ``make_env`` is a Gymnasium id or a callable returning a fresh env. Sub-env ``i`` is
    seeded with ``seed + i``; a policy with a ``seed`` method (an expert) is seeded too.
    Spaces are checked against the policy's when it has them.
    """
    if n_episodes < 1 or n_envs < 1:
        raise ValueError(f"n_episodes and n_envs must be >= 1, got {n_episodes}, {n_envs}")
    if isinstance(make_env, str):
        env_id, kwargs = make_env, dict(env_kwargs or {})
        make_env = lambda: gym.make(env_id, **kwargs)  # noqa: E731
    venv = make_vec_env(make_env, min(n_envs, n_episodes))
    try:
        if hasattr(policy, "observation_space") and hasattr(policy, "action_space"):
            check_spaces_match(
                policy.observation_space,
                policy.action_space,
                venv.observation_space,
                venv.action_space,
            )
        if hasattr(policy, "seed") and callable(policy.seed):
            policy.seed(seed)
        venv.seed(seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            returns, _ = evaluate_policy(
                policy,
                venv,
                n_eval_episodes=n_episodes,
                deterministic=deterministic,
                return_episode_rewards=True,
            )
    finally:
        venv.close()
    return EvalResult(np.asarray(returns, dtype=np.float64))
