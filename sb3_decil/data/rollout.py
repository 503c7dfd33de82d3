"""One episode of an expert in a Gymnasium env, recorded as arrays."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_decil.errors import DemoCollectionError, short_repr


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
"""An expert, a callable obs -> action or anything with SB3's ``predict`` (an SB3 algorithm
such as a trained ``PPO`` or ``SAC``, an SB3 policy, an sb3_decil policy or scripted expert)."""


def action_function(expert: ExpertLike) -> Callable[[np.ndarray], np.ndarray]:
    """obs -> action: the deterministic ``predict`` of an SB3 algorithm or policy (preferred:
    a torch module is callable too, on tensors), else the callable itself; ``TypeError``
    otherwise."""
    if isinstance(expert, SB3Predictor):
        return lambda obs: expert.predict(obs, deterministic=True)[0]
    if callable(expert):
        return expert
    raise TypeError(
        "expert must be a callable obs -> action or have an SB3-style predict() (an SB3 "
        f"algorithm or policy), got {type(expert).__name__}"
    )


def seed_expert(expert: Any, seed: int | None) -> None:
    """Call ``expert.seed(seed)`` where the expert has such a method (a stochastic scripted
    expert). An SB3 algorithm's ``seed`` (an int attribute) and an sb3_decil policy's ``seed``
    setting are not methods and are left alone; nothing happens for ``seed=None``."""
    method = getattr(expert, "seed", None)
    if seed is not None and callable(method):
        method(seed)


def check_single_env(env: Any, what: str = "Demos.collect") -> None:
    """TypeError for an SB3 VecEnv, where one Gymnasium env is needed."""
    if isinstance(env, VecEnv):
        raise TypeError(
            f"{what} needs one Gymnasium env, got a {type(env).__name__} (an SB3 VecEnv, "
            "whose reset and step work on batches): pass gym.make(env_id) or the id itself to "
            "Demos.collect, or a function seed -> gym.make(env_id) to collect_demos"
        )


def env_action(action: Any, space: Any) -> np.ndarray:
    """An expert's action as the env gets it and the demos keep it: float32 (act_dim,) for a
    Box space; for a Discrete one an int64 scalar array (DemoCollectionError unless the
    expert gave one integer in the space's range, e.g. SB3's 0-d or (1,) int array)."""
    if not isinstance(space, spaces.Discrete):
        return np.asarray(action, dtype=np.float32)
    array = np.asarray(action)
    valid = array.size == 1 and array.dtype.kind in "iuf"
    if valid:
        value = array.reshape(()).item()
        valid = float(value).is_integer() and space.contains(np.int64(value))
    if not valid:
        raise DemoCollectionError(
            f"the expert returned {short_repr(action)} for the action space {space}: return "
            f"one integer in [{space.start}, {space.start + space.n})"
        )
    return np.asarray(int(value), dtype=np.int64)


def rollout_episode(
    env: Any,
    expert: ExpertLike,
    seed: int | None = None,
    execute: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Run ``expert`` for one episode of a Gymnasium ``env`` reset with ``seed``.

    Returns ``observations`` (T+1, obs_dim) float32, ``actions`` (T, act_dim) float32 (the
    expert's; (T,) int64 for a Discrete action space), ``rewards`` (T,) and, when the env put
    ``"success"`` in its ``info`` at some step, ``successes`` (T,) bool (``info["success"]``,
    False at the steps without it). With ``execute`` (expert action -> the
    action the env receives, e.g. with noise added) also ``executed_actions``, like
    ``actions``. TypeError for an SB3 VecEnv.
    """
    check_single_env(env, "rolling out an episode")
    act = action_function(expert)
    space = getattr(env, "action_space", None)
    obs, _ = env.reset(seed=seed)
    observations, actions, executed, rewards, successes = [obs], [], [], [], []
    done = reports_success = False
    while not done:
        action = env_action(act(obs), space)
        sent = action if execute is None else env_action(execute(action), space)
        obs, reward, terminated, truncated, info = env.step(sent)
        observations.append(obs)
        actions.append(action)
        executed.append(sent)
        rewards.append(float(reward))
        reports_success = reports_success or "success" in info
        successes.append(bool(info.get("success", False)))
        done = terminated or truncated
    action_dtype = np.int64 if isinstance(space, spaces.Discrete) else np.float32
    episode = {
        "observations": np.asarray(observations, dtype=np.float32),
        "actions": np.asarray(actions, dtype=action_dtype),
        "rewards": np.asarray(rewards, dtype=np.float32),
    }
    if reports_success:
        episode["successes"] = np.asarray(successes, dtype=bool)
    if execute is not None:
        episode["executed_actions"] = np.asarray(executed, dtype=action_dtype)
    return episode


def with_success_flags(episodes: list[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """``episodes`` (of :func:`rollout_episode`), each given all-False ``successes`` where it
    has none, when any of them has ``successes``; as they are otherwise."""
    if any("successes" in episode for episode in episodes):
        for episode in episodes:
            episode.setdefault("successes", np.zeros(len(episode["actions"]), dtype=bool))
    return episodes
