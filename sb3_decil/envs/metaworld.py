"""MetaWorld v3 tasks as Gymnasium / SB3 environments, their scripted experts and demos.

MetaWorld is an optional dependency (``pip install -e ".[metaworld]"``): this module
imports without it and only imports ``metaworld`` inside the functions that need it.

Facts about MetaWorld v3 (3.1.1) that shape this module:

* ``gymnasium.make("Meta-World/MT1", env_name=task, seed=seed)`` seeds the env once, at
  construction; ``reset(seed=...)`` is ignored by MetaWorld itself. The wrapper added here
  honours a reset seed by reseeding the env (see :func:`make_metaworld_env`), but the
  make-seed stays the primary source of randomness (one env per seed).
* By default the MT1 env re-draws its task at every reset from a fixed set of 50
  pre-sampled object/goal configurations. Like CCIL (``_freeze_rand_vec = False``), we instead
  draw a fresh object/goal configuration from the task's continuous reset distribution at
  every reset, using the env's own seeded RNG (``seeded_rand_vec = True``) so that it stays
  reproducible.
* Observations are 39-d float64 (cast here to float32) and the env's declared
  ``observation_space`` still has the goal bounds of the goal-hidden variant (``[0, 0]``) even
  though the goal is observed; the space exposed here uses the fully observable bounds
  (``sawyer_observation_space``). Observations are never clipped (reset observations are not
  clipped by MetaWorld either).
* Actions are 4-d in [-1, 1] (end-effector xyz delta, gripper effort); per-step rewards are
  in [0, 10]; episodes never terminate and truncate after ``max_path_length`` (500) steps;
  ``info["success"]`` (0.0 or 1.0) is the success flag of the step.
"""

from __future__ import annotations

import difflib
import functools
import os
import re
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from sb3_decil.data.collect import collect_demos, default_data_dir
from sb3_decil.data.demos import Demos, check_collection
from sb3_decil.envs.experts import ScriptedExpert
from sb3_decil.errors import is_int, missing_extra
from sb3_decil.files import as_path

if TYPE_CHECKING:
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

__all__ = [
    "MetaWorldExpert",
    "collect_metaworld_demos",
    "demo_cache_path",
    "make_metaworld_env",
    "make_metaworld_vec_env",
    "metaworld_expert",
    "metaworld_task_names",
]

OBS_DIM = 39
ACT_DIM = 4
METAWORLD_ID_PREFIX = "sb3_decil/MetaWorld-"
"""The registered id of task ``t`` is ``METAWORLD_ID_PREFIX + t``."""

MAX_EPISODE_STEPS = 500

MT50_TASKS = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "hand-insert-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-open-v3",
    "faucet-close-v3",
    "hammer-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "pick-place-wall-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "plate-slide-v3",
    "plate-slide-side-v3",
    "plate-slide-back-v3",
    "plate-slide-back-side-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "soccer-v3",
    "stick-push-v3",
    "stick-pull-v3",
    "push-v3",
    "push-wall-v3",
    "push-back-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-open-v3",
    "window-close-v3",
)
"""The 50 MT50 task names of metaworld 3.1.1 (the pinned version), known without importing it,
so that their env ids can be registered; a test checks them against the installed MetaWorld."""

_INSTALL_HINT = missing_extra("MetaWorld", "metaworld", "metaworld==3.1.1")


def _import_metaworld() -> Any:
    """Import and return the ``metaworld`` module (registers ``Meta-World/*`` gymnasium ids)."""
    try:
        import metaworld
    except ImportError as error:  # pragma: no cover - depends on the environment
        raise ImportError(_INSTALL_HINT) from error
    return metaworld


def metaworld_task_names() -> list[str]:
    """The 50 MT50 task names of the installed MetaWorld, e.g. ``"drawer-close-v3"``."""
    _import_metaworld()
    from metaworld.env_dict import MT50_V3

    return list(MT50_V3)


def _check_task(task: str) -> None:
    """Raise ``ValueError`` naming a few valid tasks if ``task`` is not an MT50 task."""
    names = metaworld_task_names()
    if task in names:
        return
    close = difflib.get_close_matches(str(task), names, n=3, cutoff=0.5)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise ValueError(
        f"unknown MetaWorld task {task!r}.{hint} Valid MT50 tasks include "
        f"{', '.join(names[:6])}, ... ({len(names)} in all; see metaworld_task_names())."
    )


def _find_wrapper(env: gym.Env, wrapper_cls: type) -> Any:
    """Return the first wrapper of type ``wrapper_cls`` in ``env``'s chain, or None."""
    current: Any = env
    while isinstance(current, gym.Wrapper):
        if isinstance(current, wrapper_cls):
            return current
        current = current.env
    return None


class MetaWorldWrapper(gym.ObservationWrapper):
    """float32 observations and a freshly drawn object/goal configuration at every reset.

    Observation: (39,) float32 ``[hand xyz (3), gripper (1), object pos+quat padded (14),
    the same 18 values of the previous frame, goal xyz (3)]``, positions in metres. The
    observation space has the env's fully observable float64 bounds cast to float32.

    ``reset(seed=s)`` reseeds the MetaWorld env's RNG with ``s`` (MetaWorld alone ignores it);
    ``reset()`` continues the RNG stream started by the make-seed.
    """

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env)
        base = cast("SawyerXYZEnv", env.unwrapped)
        bounds = base.sawyer_observation_space
        self.observation_space = spaces.Box(
            low=bounds.low.astype(np.float32),
            high=bounds.high.astype(np.float32),
            dtype=np.float32,
        )
        self.observation_space.seed(seed)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        base = cast("SawyerXYZEnv", self.env.unwrapped)
        if seed is not None:
            base.seed(int(seed))
            self.observation_space.seed(int(seed))
        # Draw a new continuous object/goal configuration from the env's own seeded RNG.
        base._freeze_rand_vec = False
        base.seeded_rand_vec = True
        return super().reset(options=options)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.asarray(observation, dtype=np.float32)


def _check_make_seed(seed: Any) -> None:
    """ValueError unless ``seed`` is an int in [0, 2**32) (MetaWorld's RNG range)."""
    if not is_int(seed) or not 0 <= seed < 2**32:
        raise ValueError(
            f"seed must be an int in [0, 2**32), got {seed!r} (MetaWorld envs are seeded at "
            "construction: they ignore reset seeds)"
        )


METAWORLD_RENDER_MODES = ("rgb_array", "depth_array")
"""The render modes passed on to MetaWorld (MuJoCo's off-screen renderer; without a display it
needs ``MUJOCO_GL=egl`` or ``osmesa`` and that library)."""


def make_metaworld_env(
    task: str,
    seed: int = 0,
    max_episode_steps: int = MAX_EPISODE_STEPS,
    render_mode: str | None = None,
) -> gym.Env:
    """Make the MetaWorld v3 task ``task`` (e.g. ``"drawer-close-v3"``) seeded with ``seed``.

    Args:
        task: an MT50 task name.
        seed: the make-seed, in [0, 2**32): it fixes every reset of this env (object and goal
            positions are re-drawn from the env's seeded RNG at each reset).
        max_episode_steps: episodes are truncated after this many steps (MetaWorld's 500 by
            default); they never terminate.
        render_mode: None or one of :data:`METAWORLD_RENDER_MODES`, passed to MetaWorld
            (what SB3's ``make_vec_env`` asks for by default; nothing is drawn before
            ``render()``).

    Returns:
        A Gymnasium env with observation space ``Box((39,), float32)`` and action space
        ``Box(-1, 1, (4,), float32)``; ``info["success"]`` is 1.0 on a successful step.

    Raises:
        ValueError: unknown task, ``seed`` not an int in [0, 2**32), ``max_episode_steps``
            not an int >= 1 or another ``render_mode``.
        ImportError: MetaWorld is not installed.
    """
    _check_task(task)
    _check_make_seed(seed)
    if not is_int(max_episode_steps) or max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be an int >= 1, got {max_episode_steps!r}")
    if render_mode is not None and render_mode not in METAWORLD_RENDER_MODES:
        raise ValueError(
            f"render_mode must be None or one of {METAWORLD_RENDER_MODES}, got {render_mode!r}"
        )
    from metaworld.wrappers import RandomTaskSelectWrapper

    env = gym.make(
        "Meta-World/MT1",
        env_name=task,
        seed=int(seed),
        render_mode=render_mode,
        disable_env_checker=True,
    )
    # Stop MT1's per-reset choice among its 50 fixed tasks (it would freeze the configuration
    # again); set one task once so that the goal is observable and the task data is loaded.
    selector = _find_wrapper(env, RandomTaskSelectWrapper)
    if selector is None:  # pragma: no cover - guards against MetaWorld layout changes
        raise RuntimeError("unexpected MetaWorld env layout: no RandomTaskSelectWrapper")
    selector.toggle_sample_tasks_on_reset(False)
    base = cast("SawyerXYZEnv", env.unwrapped)
    base.set_task(selector.tasks[0])
    # MetaWorld raises when stepping past max_path_length: keep it equal to the time limit.
    base.max_path_length = int(max_episode_steps)
    time_limit = _find_wrapper(env, gym.wrappers.TimeLimit)
    if time_limit is not None:
        time_limit._max_episode_steps = int(max_episode_steps)
    return MetaWorldWrapper(env, int(seed))


def make_metaworld_vec_env(
    task: str,
    n_envs: int,
    seed: int,
    vec_env_cls: type[DummyVecEnv | SubprocVecEnv] = DummyVecEnv,
) -> VecEnv:
    """An SB3 VecEnv of ``n_envs`` copies of ``task``; sub-env ``i`` has make-seed ``seed + i``.

    Each sub-env is wrapped in SB3's ``Monitor`` (no log file), so ``info["episode"]`` carries
    the episode return and length. Distinct make-seeds are needed because MetaWorld ignores
    reset seeds (an SB3 ``VecEnv.seed`` call would reseed them through our wrapper, though).
    """
    _check_task(task)
    if not is_int(n_envs) or n_envs < 1:
        raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}")
    _check_make_seed(seed)
    _check_make_seed(seed + n_envs - 1)

    def factory(index: int) -> Callable[[], gym.Env]:
        return lambda: Monitor(make_metaworld_env(task, seed + index))

    return vec_env_cls([factory(i) for i in range(n_envs)])


# ---------------------------------------------------------------------- scripted experts
def _camel_words(name: str) -> list[str]:
    return [w.lower() for w in re.findall(r"[A-Z][a-z0-9]*|[a-z0-9]+", name)]


def _policy_class(task: str) -> type:
    """The ``metaworld.policies`` class scripted for ``task``; ``ValueError`` if none."""
    _import_metaworld()
    import metaworld.policies as policies

    mapping = getattr(policies, "ENV_POLICY_MAP", {})
    if task in mapping:
        return mapping[task]
    candidates = {
        name: obj
        for name, obj in vars(policies).items()
        if isinstance(obj, type) and name.startswith("Sawyer") and name.endswith("Policy")
    }
    words = task.lower().replace("_", "-").split("-")
    exact = "Sawyer" + "".join(w.capitalize() for w in words) + "Policy"
    if exact in candidates:
        return candidates[exact]

    def squash(text: str) -> str:
        return re.sub(r"[^a-z0-9]", "", text.lower())

    wanted = squash("sawyer" + task + "policy")
    for name, cls in candidates.items():
        if squash(name) == wanted:
            return cls
    # Irregular names such as "peg-insert-side-v3" -> SawyerPegInsertionSideV3Policy: every
    # word of the task is a prefix of the matching word of the class name.
    for name, cls in candidates.items():
        class_words = _camel_words(name)[1:-1]  # drop "sawyer" and "policy"
        if len(class_words) == len(words) and all(
            c.startswith(w) for w, c in zip(words, class_words, strict=True)
        ):
            return cls
    raise ValueError(f"metaworld.policies has no scripted policy for task {task!r}")


def _refuse_space(space: Any) -> None:
    """The setter of a MetaWorld expert's spaces: ``BasePolicy.__init__`` assigns None (the
    spaces are then read from an env on first access); any other value is refused."""
    if space is not None:
        raise AttributeError("a MetaWorld expert's spaces are those of its task's env")


class MetaWorldExpert(ScriptedExpert):
    """Scripted MetaWorld expert: obs (39,) or (B, 39) -> action (4,) or (B, 4), float32,
    clipped to [-1, 1] (the scripted policies may exceed the range). Its spaces are those of
    :func:`make_metaworld_env` (read from one env of the task on first access)."""

    def __init__(self, task: str) -> None:
        policy = _policy_class(task)()
        super().__init__(None, None)  # type: ignore[arg-type]  # read on first access
        self.task = task
        self.policy = policy

    @functools.cached_property
    def _spaces(self) -> tuple[spaces.Box, spaces.Box]:
        env = make_metaworld_env(self.task, seed=0)
        try:
            # Box spaces (make_metaworld_env's; gymnasium types them Space)
            return cast(spaces.Box, env.observation_space), cast(spaces.Box, env.action_space)
        finally:
            env.close()

    @property  # type: ignore[override]  # a read-only Box where SB3 declares a Space
    def observation_space(self) -> spaces.Box:
        return self._spaces[0]

    @observation_space.setter
    def observation_space(self, space: Any) -> None:
        _refuse_space(space)

    @property  # type: ignore[override]  # a read-only Box where SB3 declares a Space
    def action_space(self) -> spaces.Box:
        return self._spaces[1]

    @action_space.setter
    def action_space(self, space: Any) -> None:
        _refuse_space(space)

    obs_dim = OBS_DIM  # known without making an env

    def act(self, observations: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            # Raised by several scripted policies on every step; the action is clipped below.
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            actions = [self.policy.get_action(row) for row in observations]
        return np.clip(np.asarray(actions, dtype=np.float32), -1.0, 1.0)

    def __repr__(self) -> str:
        return f"MetaWorldExpert({self.task!r}, {type(self.policy).__name__})"


def metaworld_expert(task: str) -> MetaWorldExpert:
    """The scripted expert of an MT50 task as a callable obs -> action (see MetaWorldExpert)."""
    _check_task(task)
    return MetaWorldExpert(task)


# ---------------------------------------------------------------------- demonstrations
def demo_cache_path(
    task: str,
    n_episodes: int,
    seed: int,
    data_dir: str | os.PathLike | None = None,
    only_successful: bool = True,
) -> Path:
    """``{data_dir}/metaworld/{task}_n{n_episodes}_seed{seed}.npz`` (``_all`` before ``.npz``
    when failed episodes are kept too); ``data_dir`` defaults to
    :func:`sb3_decil.data.collect.default_data_dir`."""
    suffix = "" if only_successful else "_all"
    root = default_data_dir() if data_dir is None else as_path(data_dir, "data_dir")
    return root / "metaworld" / f"{task}_n{n_episodes}_seed{seed}{suffix}.npz"


def collect_metaworld_demos(
    task: str,
    n_episodes: int,
    seed: int,
    data_dir: str | os.PathLike | None = None,
    only_successful: bool = True,
    cache: bool = True,
    max_attempts: int | None = None,
) -> Demos:
    """Scripted-expert demos of ``task``: ``n_episodes`` full 500-step episodes.

    Attempt ``k`` rolls the expert out once in a fresh env whose make-seed is
    ``derived_seed(seed, k)`` (:func:`~sb3_decil.data.collect.collect_demos`), so the same
    arguments always give the same demos; with ``only_successful`` an attempt is kept only if
    ``info["success"]`` was set at some step. With ``cache`` the demos are read from, or
    written to, :func:`demo_cache_path`.

    Returns:
        Demos with observations (N, 39) float32, actions (N, 4) float32 in [-1, 1], rewards
        (N,) in [0, 10] and successes (N,) bool, N = 500 * n_episodes.

    Raises:
        ValueError: unknown task; DemosError (a ValueError): ``n_episodes`` not an int >= 1 or
            ``seed`` not an int >= 0.
        DemoCollectionError: (a RuntimeError) fewer successful episodes than asked within
            ``max_attempts`` attempts (default ``3 * n_episodes``).
    """
    _check_task(task)
    check_collection(n_episodes, seed, seed_optional=False)  # before naming a cache file
    path = demo_cache_path(task, n_episodes, seed, data_dir, only_successful) if cache else None
    env_id = METAWORLD_ID_PREFIX + task  # what the demos record (their envs are MetaWorld's MT1)
    if path is not None and path.exists():  # before building the expert (it loads MuJoCo data)
        return Demos.load(path).with_env_id(env_id)
    demos = collect_demos(
        lambda make_seed: make_metaworld_env(task, make_seed),
        metaworld_expert(task),
        n_episodes,
        seed,
        only_successful=only_successful,
        max_attempts=max_attempts,
        reset_with_seed=False,
    ).with_env_id(env_id)
    if path is not None:
        demos.save(path)
    return demos
