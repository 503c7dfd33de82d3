"""One episode of an expert in a Gymnasium env, recorded as arrays."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class SB3Predictor(Protocol):
    """Anything with SB3's ``predict(observation, state, episode_start, deterministic)``."""

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]: ...


ExpertLike = Callable[[np.ndarray], np.ndarray] | SB3Predictor
"""An expert: a callable obs -> action, or an SB3-style policy (its ``predict`` is used)."""


def action_function(expert: ExpertLike) -> Callable[[np.ndarray], np.ndarray]:
    """obs -> action: an SB3-style policy's deterministic ``predict`` (preferred: a torch
    module is callable too, on tensors), else the callable itself; ``TypeError`` otherwise."""
    if isinstance(expert, SB3Predictor):
        return lambda obs: expert.predict(obs, deterministic=True)[0]
    if callable(expert):
        return expert
    raise TypeError(
        "expert must be a callable obs -> action or have an SB3-style predict(), got "
        f"{type(expert).__name__}"
    )


def rollout_episode(
    env: Any,
    expert: ExpertLike,
    seed: int | None = None,
    execute: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Run ``expert`` for one episode of a Gymnasium ``env`` reset with ``seed``.

    Returns ``observations`` (T+1, obs_dim) float32, ``actions`` (T, act_dim) float32 (the
    expert's), ``rewards`` (T,) and ``successes`` (T,) bool (``info["success"]``, False when
    absent). With ``execute`` (expert action -> the action the env receives, e.g. with noise
    added) also ``executed_actions`` (T, act_dim) float32.
    """
    act = action_function(expert)
    obs, _ = env.reset(seed=seed)
    observations, actions, executed, rewards, successes = [obs], [], [], [], []
    done = False
    while not done:
        action = np.asarray(act(obs), dtype=np.float32)
        sent = action if execute is None else np.asarray(execute(action), dtype=np.float32)
        obs, reward, terminated, truncated, info = env.step(sent)
        observations.append(obs)
        actions.append(action)
        executed.append(sent)
        rewards.append(float(reward))
        successes.append(bool(info.get("success", False)))
        done = terminated or truncated
    episode = {
        "observations": np.asarray(observations, dtype=np.float32),
        "actions": np.asarray(actions, dtype=np.float32),
        "rewards": np.asarray(rewards, dtype=np.float32),
        "successes": np.asarray(successes, dtype=bool),
    }
    if execute is not None:
        episode["executed_actions"] = np.asarray(executed, dtype=np.float32)
    return episode
