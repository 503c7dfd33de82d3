"""Evaluation of any SB3-style predictor (``predict(obs, state, episode_start, deterministic)``)."""

from __future__ import annotations

import inspect
import itertools
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv
from tqdm.auto import tqdm

from sb3_decil.data.rollout import seed_expert
from sb3_decil.errors import EnvError, checked_seed, is_int
from sb3_decil.spaces import check_spaces_match, warn_if_vec_normalize
from sb3_decil.wrappers import (
    SCALED_NOISE_MODES,
    ActionNoise,
    ObservationNoise,
    check_noise_level,
    mode_settings,
)


@dataclass(frozen=True)
class EvalResult:
    """Episode returns of one evaluation; ``sem`` is the standard error of the mean."""

    returns: np.ndarray
    """(n_episodes,) undiscounted episode returns."""

    @property
    def mean(self) -> float:
        """Mean return over the episodes."""
        return float(np.mean(self.returns))

    @property
    def sem(self) -> float:
        """Standard error of the mean return (sample std / sqrt(n); NaN for one episode)."""
        n = len(self.returns)
        return float(np.std(self.returns, ddof=1) / np.sqrt(n)) if n > 1 else float("nan")

    def __str__(self) -> str:
        return f"{self.mean:.2f} ± {self.sem:.2f} (n={len(self.returns)})"


def _check_policy_spaces(policy: Any, venv: VecEnv) -> None:
    """Raise SpaceMismatchError if a policy that has spaces disagrees with the env's."""
    if hasattr(policy, "observation_space") and hasattr(policy, "action_space"):
        check_spaces_match(
            policy.observation_space, policy.action_space, venv.observation_space, venv.action_space
        )


def _seed_run(policy: Any, venv: VecEnv, seed: int) -> None:
    """Check the spaces, then seed ``venv`` (sub-env ``i`` with ``seed + i``) and a policy that
    has a ``seed`` method (a stochastic expert) with ``seed``."""
    _check_policy_spaces(policy, venv)
    seed_expert(policy, seed)
    venv.seed(seed)


def check_env(env: Any, what: str = "make_env(seed)") -> Any:
    """``env`` when it has what an env needs (``reset``, ``step``, ``observation_space``,
    ``action_space``), else :class:`~sb3_decil.errors.EnvError` naming ``what`` gave it."""
    needed = ("reset", "step", "observation_space", "action_space")
    if not all(hasattr(env, name) for name in needed):
        raise EnvError(
            f"{what} must return a Gymnasium env (reset, step and spaces), got {type(env).__name__}"
        )
    return env


def make_vec_env(make_env: Callable[[], gym.Env], n_envs: int) -> DummyVecEnv:
    """A DummyVecEnv of ``n_envs`` Monitor-wrapped envs that write no files."""
    return DummyVecEnv([lambda: Monitor(make_env()) for _ in range(n_envs)])


def evaluate(
    policy: Any,
    make_env: Callable[[], gym.Env] | str | VecEnv,
    n_episodes: int = 100,
    seed: int = 0,
    n_envs: int = 10,
    deterministic: bool = True,
    env_kwargs: dict[str, Any] | None = None,
) -> EvalResult:
    """Mean return of ``policy`` over ``n_episodes`` seeded episodes, run ``n_envs`` at a time.

    ``make_env`` is a Gymnasium id, a callable returning a fresh env (``make_env()``, or
    ``make_env(seed)`` as :func:`evaluate_under_noise` takes it, called with ``seed + i``), or
    an SB3 VecEnv (used as it is, ``n_envs`` aside, and left open; a warning if it normalizes
    observations with ``VecNormalize``). Sub-env ``i`` is seeded with ``seed + i``; a policy
    with a ``seed`` method (an expert) is seeded too. Spaces are checked against the policy's
    when it has them. ``deterministic`` is passed to ``predict``; ``env_kwargs`` go to
    ``gym.make`` when ``make_env`` is an id.
    """
    if n_episodes < 1 or n_envs < 1:
        raise ValueError(f"n_episodes and n_envs must be >= 1, got {n_episodes}, {n_envs}")
    checked_seed(seed)
    if isinstance(make_env, VecEnv):
        _seed_run(policy, make_env, seed)
        returns = run_episodes(policy, make_env, n_episodes, deterministic)["returns"]
        return EvalResult(np.asarray(returns, dtype=np.float64))
    if isinstance(make_env, str):
        env_id, kwargs = make_env, dict(env_kwargs or {})
        make_env = lambda: gym.make(env_id, **kwargs)  # noqa: E731
    make_one = _unseeded_factory(make_env, seed)
    venv = make_vec_env(lambda: check_env(make_one(), "make_env()"), min(n_envs, n_episodes))
    try:
        _seed_run(policy, venv, seed)
        returns = run_episodes(policy, venv, n_episodes, deterministic)["returns"]
    finally:
        venv.close()
    return EvalResult(np.asarray(returns, dtype=np.float64))


def _binds(signature: inspect.Signature, *arguments: Any) -> bool:
    """Whether a function of ``signature`` can be called with ``arguments``."""
    try:
        signature.bind(*arguments)
    except TypeError:
        return False
    return True


def _unseeded_factory(make_env: Any, seed: int) -> Callable[[], Any]:
    """``make_env`` as a function without arguments: a ``make_env(seed)`` (what
    :func:`evaluate_under_noise` takes) is called with ``seed + i`` for the i-th env it makes;
    TypeError for anything that takes neither form."""
    if not callable(make_env):
        raise TypeError(
            "make_env must be a Gymnasium id, a function returning an env or a VecEnv, got "
            f"{type(make_env).__name__}"
        )
    try:
        signature = inspect.signature(make_env)
    except ValueError:  # no signature to check (a builtin)
        return cast(Callable[[], Any], make_env)
    if _binds(signature):
        return cast(Callable[[], Any], make_env)
    if not _binds(signature, 0):
        raise TypeError(
            f"make_env must be callable as make_env() or make_env(seed), got one taking {signature}"
        )
    made = itertools.count(seed)
    return lambda: make_env(next(made))


@dataclass(frozen=True)
class NoiseEvalRow:
    """Result of one noise level: returns (mean, SEM over episodes) and success rates.

    ``success_any``: fraction of episodes with ``info["success"]`` at any step;
    ``success_final``: fraction successful at the last step (the paper's definition); both NaN
    (shown as n/a) for an env that reports no success.
    """

    level: float
    mean_return: float
    sem_return: float
    success_any: float
    success_final: float
    n_episodes: int
    episodes_per_s: float


EnvFactory = Callable[[int], gym.Env] | Callable[[], gym.Env] | str
"""What :func:`evaluate_under_noise` and DART take as ``make_env``: ``make_env(seed)``, a
function without arguments, or a Gymnasium id."""


def seeded_env_factory(make_env: EnvFactory) -> Callable[[int], gym.Env]:
    """``make_env`` as a ``make_env(seed) -> env``: a Gymnasium id is made with ``gym.make``
    and a function without arguments is called as it is (the seed unused; each env is reset
    with it); TypeError for anything else (an env, a function of two arguments), and
    :class:`~sb3_decil.errors.EnvError` when a call returns something that is not an env."""
    if isinstance(make_env, str):
        env_id = make_env
        return lambda seed: gym.make(env_id)
    if not callable(make_env):
        hint = (
            " (noise levels need fresh envs; evaluate() and SB3's evaluate_policy run an env or "
            "VecEnv as it is)"
            if hasattr(make_env, "step")
            else ""
        )
        raise TypeError(
            f"make_env must be a Gymnasium id or a function seed -> env, got "
            f"{type(make_env).__name__}{hint}"
        )
    try:
        signature: inspect.Signature | None = inspect.signature(make_env)
    except ValueError:  # no signature to check (a builtin): called with the seed
        signature = None
    if signature is None or _binds(signature, 0):
        make_seeded = cast(Callable[[int], gym.Env], make_env)
        return lambda seed: check_env(make_seeded(seed))
    if _binds(signature):
        make_unseeded = cast(Callable[[], gym.Env], make_env)
        return lambda seed: check_env(make_unseeded())
    raise TypeError(
        f"make_env must be callable as make_env(seed) or make_env(), got one taking {signature}"
    )


def _check_noise_arguments(
    policy: Any,
    make_env: EnvFactory,
    levels: Sequence[float],
    n_episodes: int,
    n_envs: int,
    seed: int,
    obs_noise: tuple[str | None, np.ndarray | None],
    act_noise: tuple[str | None, np.ndarray | None],
) -> Callable[[int], gym.Env]:
    """:func:`evaluate_under_noise`'s checks; returns ``make_env`` as a ``make_env(seed)``."""
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(f"policy must have a predict method, got {type(policy).__name__}")
    if isinstance(getattr(policy, "action_space", None), gym.spaces.Discrete) and act_noise[0]:
        raise ValueError(
            f"the policy's actions are {policy.action_space}, class indices that take no "
            f"noise, but act_mode is {act_noise[0]!r}: pass act_mode=None (sensor noise only)"
        )
    make_env = seeded_env_factory(make_env)
    checked_seed(seed)
    for name, count in (("n_episodes", n_episodes), ("n_envs", n_envs)):
        if not is_int(count):
            raise TypeError(f"{name} must be an int, got {count!r}")
        if count < 1:
            raise ValueError(f"{name} must be >= 1, got {count}")
    if isinstance(levels, str) or not isinstance(levels, Sequence | np.ndarray):
        raise TypeError(f"levels must be a sequence of numbers, e.g. [0.0, 1.0], got {levels!r}")
    if len(levels) == 0:
        raise ValueError("levels is empty")
    for side, (mode, std) in (("obs", obs_noise), ("act", act_noise)):
        if std is not None and mode in (None, "mix"):  # every other mode scales by std
            raise ValueError(
                f"{side}_std scales modes 'gaussian', 'ou' and 'outliers', but {side}_mode is "
                f"{mode!r}, which ignores it: pass {side}_mode='gaussian' (or 'ou', 'outliers')"
            )
        if mode is None:
            continue
        for level in levels:
            check_noise_level(level, mode, f"{side}_mode={mode!r}")
    if obs_noise[0] in SCALED_NOISE_MODES and act_noise[0] == "mix":
        warnings.warn(
            f"obs_mode={obs_noise[0]!r} reads each level as a multiple of the std, and "
            "act_mode='mix' (the default) also replaces each action by a random one with the "
            "level as probability: pass act_mode=None for sensor noise only",
            UserWarning,
            stacklevel=3,
        )
    return make_env


def _checked_obs_noise_options(options: Any, obs_mode: str | None) -> dict[str, float]:
    """``obs_noise_options`` checked as ObservationNoise's settings of ``obs_mode``: TypeError
    for anything but a dict or an unknown name, ValueError for a setting of another mode or a
    bad value (:func:`~sb3_decil.wrappers.mode_settings`)."""
    if options is None:
        return {}
    if not isinstance(options, dict):
        raise TypeError(f"obs_noise_options must be a dict, got {type(options).__name__}")
    known = ("time_constant", "outlier_rate", "outlier_scale")
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise TypeError(f"obs_noise_options: unknown settings {unknown}; known: {list(known)}")
    if obs_mode is None:
        raise ValueError("obs_noise_options set the observation noise, but obs_mode is None")
    mode_settings("obs_noise_options", obs_mode, **options)
    return dict(options)


def _noisy_vec_env(
    make_base_env: Callable[[int], gym.Env],
    level: float,
    n_envs: int,
    obs_noise: tuple[str | None, np.ndarray | None, dict[str, float]],
    act_noise: tuple[str | None, np.ndarray | None],
    vec_env_cls: type[DummyVecEnv | SubprocVecEnv],
) -> VecEnv:
    """A VecEnv whose sub-env ``i`` is ``make_base_env(i)`` under fresh noise wrappers: (mode,
    std, options) on the observations, (mode, std) on the actions (none on a side whose mode
    is None)."""
    obs_mode, obs_std, obs_options = obs_noise
    act_mode, act_std = act_noise

    def factory(index: int) -> Callable[[], gym.Env]:
        def build() -> gym.Env:
            env = make_base_env(index)
            if obs_mode is not None:
                env = ObservationNoise(env, level, mode=obs_mode, std=obs_std, **obs_options)
            if act_mode is not None:
                env = ActionNoise(env, level, mode=act_mode, std=act_std)
            return Monitor(env)

        return build

    return vec_env_cls([factory(i) for i in range(n_envs)])


def run_episodes(
    policy: Any, venv: VecEnv, n_episodes: int, deterministic: bool = True
) -> dict[str, np.ndarray]:
    """Roll out ``policy`` in ``venv`` until ``n_episodes`` episodes are done; a recurrent
    policy gets its ``state`` back and ``episode_start`` flags, as in SB3's ``evaluate_policy``.

    Sub-env ``i`` contributes ``(n_episodes + i) // n_envs`` episodes (as SB3's
    ``evaluate_policy``), so no env's short episodes are over-represented. Returns arrays of
    per-episode ``returns``, ``lengths``, ``success_any`` and ``success_final`` (NaN where the env
    never reports ``info["success"]``, as Intersection). A ``VecNormalize``-wrapped ``venv``
    gets a warning (sb3_decil policies normalize their own inputs).
    """
    warn_if_vec_normalize(venv, stacklevel=4)
    n_envs = venv.num_envs
    targets = np.array([(n_episodes + i) // n_envs for i in range(n_envs)])
    counts = np.zeros(n_envs, dtype=int)
    running_return = np.zeros(n_envs)
    running_length = np.zeros(n_envs, dtype=int)
    running_success = np.zeros(n_envs, dtype=bool)
    results: dict[str, list] = {
        "returns": [],
        "lengths": [],
        "success_any": [],
        "success_final": [],
    }
    observations = venv.reset()
    states = None  # a recurrent policy's state, passed back as SB3's evaluate_policy does
    episode_starts = np.ones(n_envs, dtype=bool)
    reports_success = False
    while (counts < targets).any():
        actions, states = policy.predict(
            observations, state=states, episode_start=episode_starts, deterministic=deterministic
        )
        observations, rewards, dones, infos = venv.step(actions)
        episode_starts = np.asarray(dones, dtype=bool)
        running_return += rewards
        running_length += 1
        for i in range(n_envs):
            reports_success |= "success" in infos[i]
            success = bool(infos[i].get("success", False))
            running_success[i] |= success
            if dones[i]:
                if counts[i] < targets[i]:
                    results["returns"].append(running_return[i])
                    results["lengths"].append(running_length[i])
                    results["success_any"].append(running_success[i])
                    results["success_final"].append(success)
                    counts[i] += 1
                running_return[i], running_length[i], running_success[i] = 0.0, 0, False
    episodes = {key: np.asarray(value) for key, value in results.items()}
    if not reports_success:
        for key in ("success_any", "success_final"):
            episodes[key] = np.full(len(episodes[key]), np.nan)
    return episodes


def evaluate_under_noise(
    policy: Any,
    make_env: EnvFactory,
    levels: Sequence[float],
    n_episodes: int = 30,
    seed: int = 0,
    n_envs: int = 10,
    obs_mode: str | None = "mix",
    act_mode: str | None = "mix",
    obs_std: np.ndarray | None = None,
    act_std: np.ndarray | None = None,
    deterministic: bool = True,
    vec_env_cls: type[DummyVecEnv | SubprocVecEnv] = DummyVecEnv,
    progress_bar: bool = False,
    obs_noise_options: dict[str, float] | None = None,
) -> list[NoiseEvalRow]:
    """Evaluate ``policy`` with observation and action noise of each level in ``levels``.

    ``make_env(seed)`` returns a fresh env (or give ``make_env()`` or a Gymnasium id); sub-env
    ``i`` is made with ``seed + i`` (MetaWorld ignores reset seeds) and its noise wrappers are
    seeded with ``seed + i`` too, so every level sees the same episodes and an evaluation
    repeats exactly; a policy with a ``seed`` method (a stochastic expert) is reseeded with
    ``seed`` at each level too. The same level perturbs observations (``obs_mode``) and actions
    (``act_mode``), as in the paper; see :mod:`sb3_decil.wrappers` for the modes. A mode of None
    leaves that side clean (sensor noise only: ``act_mode=None``). ``obs_std`` / ``act_std``
    scale modes ``"gaussian"``, ``"ou"`` and ``"outliers"`` (a ValueError with ``"mix"`` or
    None), and ``obs_noise_options`` sets :class:`~sb3_decil.wrappers.ObservationNoise`'s
    ``time_constant`` (mode ``"ou"``) or ``outlier_rate`` and ``outlier_scale`` (mode
    ``"outliers"``). A scaled ``obs_mode`` with ``act_mode="mix"`` (the default) warns: that
    level is then also the probability of a random action. A level is a fraction in mode
    ``"mix"`` and a multiple of ``std`` in the others; ``obs_std`` (obs_dim,) and ``act_std``
    (act_dim,) are in raw units (default: 1 per dim). ``n_episodes`` (default 30) run ``n_envs``
    at a time in a ``vec_env_cls``, ``deterministic`` is passed to ``predict``, and
    ``progress_bar`` shows a bar over the levels. Every argument and level is checked before the
    first episode runs (TypeError for a wrong type of policy, ``make_env``, count or ``levels``;
    ValueError for a wrong value or a level that is not a number;
    :class:`~sb3_decil.errors.HyperparameterError` for a seed that is not an int in
    [0, 2**63 - 1]; :class:`~sb3_decil.errors.EnvError` when ``make_env`` returns no env).
    """
    make_env = _check_noise_arguments(
        policy,
        make_env,
        levels,
        n_episodes,
        n_envs,
        seed,
        (obs_mode, obs_std),
        (act_mode, act_std),
    )
    obs_options = _checked_obs_noise_options(obs_noise_options, obs_mode)
    n_envs = min(n_envs, n_episodes)
    # In-process VecEnvs share one set of base envs over all levels (making a MetaWorld env
    # costs ~0.7 s); resetting with the seed gives every level the same episodes anyway.
    share_envs = issubclass(vec_env_cls, DummyVecEnv)
    base_envs: dict[int, gym.Env] = {}

    def make_base_env(index: int) -> gym.Env:
        if not share_envs:
            return make_env(seed + index)
        if index not in base_envs:
            base_envs[index] = make_env(seed + index)
        return base_envs[index]

    rows = []
    try:
        for level in tqdm(
            list(levels), desc="noise levels", unit="level", disable=not progress_bar
        ):
            venv = _noisy_vec_env(
                make_base_env,
                float(level),
                n_envs,
                (obs_mode, obs_std, obs_options),
                (act_mode, act_std),
                vec_env_cls,
            )
            try:
                _seed_run(policy, venv, seed)
                start = time.perf_counter()
                episodes = run_episodes(policy, venv, n_episodes, deterministic)
                elapsed = time.perf_counter() - start
            finally:
                if not share_envs:
                    venv.close()
            result = EvalResult(episodes["returns"].astype(np.float64))
            rows.append(
                NoiseEvalRow(
                    level=float(level),
                    mean_return=result.mean,
                    sem_return=result.sem,
                    success_any=float(episodes["success_any"].mean()),
                    success_final=float(episodes["success_final"].mean()),
                    n_episodes=len(result.returns),
                    episodes_per_s=len(result.returns) / elapsed,
                )
            )
    finally:
        for env in base_envs.values():
            env.close()
    return rows


def format_table(rows: Sequence[NoiseEvalRow]) -> str:
    """Markdown table of :func:`evaluate_under_noise` rows."""
    lines = [
        "| noise level | return (mean ± SEM) | success (any step) | success (final step) | episodes | episodes/s |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        success_any, success_final = (
            "n/a" if np.isnan(x) else f"{x:.2f}" for x in (row.success_any, row.success_final)
        )
        lines.append(
            f"| {row.level:g} | {row.mean_return:.2f} ± {row.sem_return:.2f} | {success_any} | "
            f"{success_final} | {row.n_episodes} | {row.episodes_per_s:.1f} |"
        )
    return "\n".join(lines)
