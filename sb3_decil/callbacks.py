"""Stable-Baselines3 callbacks during ``learn_from_demos``.

``policy.learn_from_demos(demos, callback=...)`` takes SB3's own ``BaseCallback`` objects
(``EvalCallback``, ``CheckpointCallback``, ``CallbackList``, ``StopTrainingOnNoModelImprovement``
inside an ``EvalCallback``, ``ProgressBarCallback``, user subclasses, or a list of them) beside
an epoch function. :class:`SB3CallbackHooks` turns them into the training loop's
:class:`~sb3_decil.training.TrainingHooks`:

- one ``on_step`` per gradient step; ``num_timesteps`` (and ``n_calls``) count gradient steps,
  so ``EvalCallback(eval_freq=500)`` evaluates every 500 steps;
- ``on_rollout_start`` / ``on_rollout_end`` around each epoch;
- ``self.model`` is a :class:`DemoLearner`: ``.policy`` is the sb3_decil policy, ``predict``
  is its ``predict``, and ``save`` writes our checkpoint format (``load_policy`` reads it);
  SB3's file names keep their stem: ``best_model`` -> ``best_model.safetensors``,
  ``rl_model_500_steps.zip`` -> ``rl_model_500_steps.safetensors``;
- ``self.logger`` is an SB3 ``Logger`` (no output unless given one) that also receives each
  epoch's losses as ``train/<name>``;
- ``self.locals`` has ``total_timesteps``, and after each step ``epoch``, ``steps`` and
  ``losses`` (the batch's loss tensors), after each epoch ``entry``. There is no training env:
  ``get_env()`` is a placeholder VecEnv with the policy's spaces that refuses to be stepped,
  so callbacks that read rollout locals (``dones``, ``infos``) do not apply:
  ``StopTrainingOnMaxEpisodes`` is refused with a TypeError.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypeGuard

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_decil.training import EpochCallback, TrainingHooks, as_hooks

if TYPE_CHECKING:
    import torch

CHECKPOINT_SUFFIX = ".safetensors"


class LearningPolicy(Protocol):
    """What the callbacks use of the policy being trained (every sb3_decil policy has it):
    its spaces and device, SB3's ``predict`` and a ``save(path)`` that ``load_policy`` reads."""

    observation_space: gym.Space
    action_space: gym.Space

    @property
    def device(self) -> torch.device: ...

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict(observation, state, episode_start, deterministic)``."""
        ...

    def save(self, path: str | os.PathLike) -> None: ...


class NoTrainingEnv(gym.Env):
    """A stand-in training env with the policy's spaces (SB3 callbacks ask for one); training
    from demonstrations never steps it, and nothing else may."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def _refuse(self) -> None:
        raise RuntimeError(
            "learn_from_demos trains from demonstrations: there is no training env to step "
            "(give EvalCallback its own eval_env)"
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:
        self._refuse()

    def step(self, action: Any) -> Any:
        self._refuse()


def checkpoint_path(path: str | os.PathLike) -> Path:
    """Where :meth:`DemoLearner.save` writes for the path an SB3 callback asks for: a ``.zip``
    suffix becomes ``.safetensors``, a name without suffix gets it."""
    path = Path(path)
    if path.suffix == ".zip":
        return path.with_suffix(CHECKPOINT_SUFFIX)
    if path.suffix == "":
        return path.with_name(path.name + CHECKPOINT_SUFFIX)
    return path


class DemoLearner:
    """What an SB3 callback sees as ``self.model`` while a policy learns from demos.

    Attributes:
        policy: the sb3_decil policy being trained.
        num_timesteps: gradient steps done in this ``learn_from_demos`` call.
        logger: the SB3 ``Logger`` (default: one that writes nothing, and no folder).
        env: the :class:`NoTrainingEnv` placeholder, in a ``DummyVecEnv``.
    """

    def __init__(self, policy: LearningPolicy, logger: Logger | None = None) -> None:
        self.policy = policy
        self.num_timesteps = 0
        self._total_timesteps = 0
        self.verbose = 0
        self.logger = Logger(folder=None, output_formats=[]) if logger is None else logger
        self.env = DummyVecEnv(
            [lambda: NoTrainingEnv(policy.observation_space, policy.action_space)]
        )
        self.observation_space = policy.observation_space
        self.action_space = policy.action_space

    @property
    def device(self) -> torch.device:
        return self.policy.device

    def get_env(self) -> DummyVecEnv:
        return self.env

    def get_vec_normalize_env(self) -> None:
        return None

    def set_logger(self, logger: Logger) -> None:
        self.logger = logger

    def dump_logs(self) -> None:
        self.logger.dump(self.num_timesteps)

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """The policy's ``predict`` (what ``evaluate_policy`` calls)."""
        return self.policy.predict(observation, state, episode_start, deterministic)

    def save(self, path: str | os.PathLike, *args: Any, **kwargs: Any) -> None:
        """Save the policy in sb3_decil's checkpoint format at :func:`checkpoint_path` of
        ``path``; SB3's ``exclude``/``include`` arguments do not apply and are ignored."""
        self.policy.save(checkpoint_path(path))


class SB3CallbackHooks(TrainingHooks):
    """Run an SB3 ``BaseCallback`` (or a list of them) as training-loop hooks.

    Args:
        callback: the callback; a list becomes SB3's ``CallbackList``.
        policy: the policy being trained (the callback's ``self.model.policy``).
        logger: the SB3 ``Logger`` callbacks write to, dumped after each epoch with the
            epoch's losses as ``train/<name>`` (default: one with no outputs, no files);
            e.g. ``stable_baselines3.common.logger.configure("logs", ["csv", "tensorboard"])``.
    """

    def __init__(
        self,
        callback: BaseCallback | list[BaseCallback],
        policy: LearningPolicy,
        logger: Logger | None = None,
    ) -> None:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        self.callback = callback
        self.model = DemoLearner(policy, logger)
        self._epoch = 0

    def on_training_start(self, info: dict[str, int]) -> None:
        self.model.num_timesteps = 0
        self.model._total_timesteps = info["total_steps"]
        with warnings.catch_warnings():
            # EvalCallback compares its env's type with the training env's, and there is none:
            # the placeholder is a DummyVecEnv whatever VecEnv the evaluation runs on
            warnings.filterwarnings("ignore", message="Training and eval env are not of the same")
            # SB3 types the model BaseAlgorithm; a DemoLearner has what callbacks use of one
            self.callback.init_callback(self.model)  # type: ignore[arg-type]
        self.callback.on_training_start({"total_timesteps": info["total_steps"]}, {})

    def on_epoch_start(self, epoch: int) -> None:
        self._epoch = epoch
        self.callback.on_rollout_start()

    def on_step(self, steps: int, parts: dict[str, torch.Tensor]) -> bool:
        self.model.num_timesteps = steps
        self.callback.update_locals({"epoch": self._epoch, "steps": steps, "losses": parts})
        return self.callback.on_step()

    def on_epoch_end(self, entry: dict[str, float]) -> None:
        for key, value in entry.items():
            self.model.logger.record(f"train/{key}", value)
        self.callback.update_locals({"entry": entry})
        self.callback.on_rollout_end()
        self.model.logger.dump(step=self.model.num_timesteps)

    def on_training_end(self) -> None:
        self.callback.on_training_end()


def _is_callback_list(callback: Any) -> TypeGuard[list[BaseCallback]]:
    return (
        isinstance(callback, list)
        and len(callback) > 0
        and all(isinstance(c, BaseCallback) for c in callback)
    )


ROLLOUT_CALLBACKS = (StopTrainingOnMaxEpisodes,)
"""SB3 callbacks that read rollout locals (``dones``): refused, as there are no episodes."""


def _refuse_rollout_callbacks(callback: BaseCallback | list[BaseCallback]) -> None:
    """TypeError for a :data:`ROLLOUT_CALLBACKS` instance in ``callback``, also inside a
    ``CallbackList`` or an event callback (``EvalCallback``'s, ``EveryNTimesteps``')."""
    for item in callback if isinstance(callback, list) else [callback]:
        if isinstance(item, ROLLOUT_CALLBACKS):
            raise TypeError(
                f"{type(item).__name__} counts rollout episodes, and training on demos has "
                "none: limit training with n_epochs or gradient_steps instead"
            )
        nested = [*getattr(item, "callbacks", [])]
        nested += [getattr(item, name, None) for name in ("callback", "callback_on_new_best")]
        nested = [c for c in nested if isinstance(c, BaseCallback)]
        if nested:
            _refuse_rollout_callbacks(nested)


def as_training_hooks(
    callback: EpochCallback | BaseCallback | list[BaseCallback] | TrainingHooks | None,
    policy: LearningPolicy,
) -> TrainingHooks | None:
    """What ``learn_from_demos`` accepts as ``callback``, as training-loop hooks (checked
    before anything is fitted or trained): None; an SB3 ``BaseCallback`` or a non-empty list
    of them (:class:`SB3CallbackHooks`); :class:`~sb3_decil.training.TrainingHooks`; a function
    ``entry -> bool | None`` called after each epoch. ``TypeError`` for anything else."""
    if isinstance(callback, list | tuple) and not callback:
        raise TypeError("callback is an empty list: pass None for no callback")
    if isinstance(callback, tuple) and all(isinstance(c, BaseCallback) for c in callback):
        callback = list(callback)
    if isinstance(callback, BaseCallback) or _is_callback_list(callback):
        _refuse_rollout_callbacks(callback)
        return SB3CallbackHooks(callback, policy)
    if callback is None or isinstance(callback, TrainingHooks) or callable(callback):
        return as_hooks(callback)
    raise TypeError(
        "callback must be an SB3 BaseCallback (EvalCallback, CheckpointCallback, ...), a list "
        "of them, a function entry -> bool | None called after each epoch, a "
        f"sb3_decil.training.TrainingHooks or None; got {type(callback).__name__}"
    )
