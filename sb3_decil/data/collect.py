"""Demos from a scripted expert in any env: fresh env per episode, success filter, cache."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from sb3_decil.data.demos import Demos, check_collection, recorded_env_id
from sb3_decil.data.rollout import ExpertLike, rollout_episode, seed_expert, with_success_flags
from sb3_decil.errors import DemoCollectionError, DemosError, is_int
from sb3_decil.files import as_path


def default_data_dir() -> Path:
    """Where demo caches go by default: ``$SB3_DECIL_DATA_DIR``, else ``~/.cache/sb3_decil``."""
    return as_path(os.environ.get("SB3_DECIL_DATA_DIR", Path.home() / ".cache" / "sb3_decil"))


def derived_seed(seed: int, attempt: int) -> int:
    """A seed in [0, 2**32) for episode attempt ``attempt`` of base seed ``seed``; unlike
    ``seed + attempt`` it never repeats across base seeds."""
    state = np.random.SeedSequence([int(seed) % 2**32, int(attempt)]).generate_state(1)
    return int(state[0])


def collect_demos(
    make_env: Callable[[int], Any],
    expert: ExpertLike,
    n_episodes: int,
    seed: int,
    *,
    only_successful: bool = False,
    max_attempts: int | None = None,
    cache_path: str | os.PathLike | None = None,
    reset_with_seed: bool = True,
) -> Demos:
    """``n_episodes`` expert episodes, each in a fresh env ``make_env(s)``, s = derived_seed(seed, k)
    for attempt k = 0, 1, ...

    Args:
        make_env: seed -> a Gymnasium env (closed after its episode; Box or Discrete
            actions; not a VecEnv).
        expert: an SB3 algorithm or policy (its deterministic ``predict``), an sb3_decil
            policy or scripted expert, or a callable obs -> action; seeded with ``seed``
            first when it has a ``seed`` method.
        n_episodes: episodes to keep.
        seed: base seed; the same arguments give the same demos.
        only_successful: keep an episode only if ``info["success"]`` was set at some step.
        max_attempts: episodes to try at most (default ``3 * n_episodes``).
        cache_path: an ``.npz`` file: loaded when it exists, else written (atomically).
        reset_with_seed: reset each env with its seed too (False: with ``None``, for envs
            seeded at construction).

    The demos record the env's registered id (``env.spec.id``) as ``env_id``, and
    ``successes`` when the env reports ``info["success"]``.

    Raises:
        DemosError: ``n_episodes`` not an int >= 1, ``seed`` not an int >= 0, or
            ``max_attempts`` not an int >= ``n_episodes``.
        DemoCollectionError: fewer successful episodes than asked within ``max_attempts``.
    """
    check_collection(n_episodes, seed, seed_optional=False)
    if max_attempts is not None and (not is_int(max_attempts) or max_attempts < n_episodes):
        raise DemosError(
            f"max_attempts must be an int >= n_episodes ({n_episodes}), got {max_attempts!r}"
        )
    cache_path = None if cache_path is None else as_path(cache_path, "cache_path")
    if cache_path is not None and cache_path.exists():
        return Demos.load(cache_path)
    seed_expert(expert, seed)
    attempts = 3 * n_episodes if max_attempts is None else int(max_attempts)
    episodes: list[dict[str, np.ndarray]] = []
    env_id: str | None = None
    attempt = 0
    reported_success = False
    while len(episodes) < n_episodes and attempt < attempts:
        env_seed = derived_seed(seed, attempt)
        env = make_env(env_seed)
        env_id = env_id or recorded_env_id(env)
        try:
            episode = rollout_episode(env, expert, seed=env_seed if reset_with_seed else None)
        finally:
            env.close()
        attempt += 1
        reported_success = reported_success or "successes" in episode
        if not only_successful or episode.get("successes", np.zeros(1, bool)).any():
            episodes.append(episode)
    if len(episodes) < n_episodes:
        why = (
            ""
            if reported_success
            else ' (the env never put "success" in its info: only_successful needs one that does)'
        )
        raise DemoCollectionError(
            f"the expert succeeded in only {len(episodes)} of {attempt} episodes (seed {seed})"
            f"{why}; {n_episodes} successful episodes were requested. Pass a larger "
            "max_attempts or only_successful=False."
        )
    demos = Demos.from_episodes(with_success_flags(episodes)).with_env_id(env_id)
    if cache_path is not None:
        demos.save(cache_path)
    return demos
