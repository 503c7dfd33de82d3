"""sb3_decil policies inside imitation: a drop-in for ``imitation.algorithms.bc.BC``.

``ImitationTrainer(observation_space=..., action_space=..., rng=..., policy=DeCIL(...),
demonstrations=trajectories)`` takes the keyword names of imitation's ``BC``, and its ``train``
takes ``BC.train``'s; it trains the policy with its own loss and optimizer
(``learn_from_demos``), so DeCIL, BC and every baseline work, also as the ``bc_trainer`` of
imitation's ``SimpleDAggerTrainer`` / ``DAggerTrainer``.

DAgger and next states. DAgger labels every visited state with the expert's action but executes
the learner's action on a share of the steps, so there x_{t+1} does not follow the label a_t.
Wrap DAgger's venv in :class:`RecordExecutedActions`: the executed action then travels in each
step's info, and those steps get ``Demos.action_executed = False``. Every policy trains its
action outputs on all rows and its next-state targets (DeCIL's dynamics model and the state
block of its denoiser, JointBC's state head, StableBC's learned dynamics, DiffusionPolicy's
``diffuse_next_state`` block) only on the rows whose next state the labelled action reached;
DeCIL's denoiser still sees a learner row's measured next state as a corrupted input and
learns to map it to the expert's action. Without the wrapper every row counts as executed.

Normalizers are fitted on the first ``train`` call's data (DAgger's round 0) and kept after:
refitting would change the meaning of the trained weights' inputs and outputs from one round
to the next.

This module needs ``imitation`` (``pip install torch==2.13.0 imitation==1.0.1`` before
sb3-decil: imitation 1.0.1 pins gymnasium 0.29 and stable-baselines3 2.2.1).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

try:
    from imitation.algorithms import base as imitation_base
    from imitation.algorithms import bc as imitation_bc
    from imitation.util import logger as imitation_logger
except ImportError as error:  # pragma: no cover - depends on the environment
    raise ImportError(
        "sb3_decil.integrations.imitation needs the imitation package: "
        "pip install torch==2.13.0 imitation==1.0.1, then sb3-decil (imitation 1.0.1 pins "
        "gymnasium 0.29 and stable-baselines3 2.2.1, so MetaWorld cannot share that "
        f"environment). Import failed with: {error}"
    ) from error

from sb3_decil.data.demos import EXECUTED_ACTION_KEY, Demos
from sb3_decil.errors import SpaceMismatchError
from sb3_decil.policies.base import ImitationPolicy
from sb3_decil.policies.decil import DeCIL
from sb3_decil.training import TrainingHooks, positive_int

__all__ = [
    "ImitationTrainer",
    "RecordExecutedActions",
    "reconstruct_dagger_trainer",
]


class RecordExecutedActions(VecEnvWrapper):
    """Write the action each env really executed into its step info, under
    :data:`~sb3_decil.data.demos.EXECUTED_ACTION_KEY` (a list of floats).

    Wrap DAgger's venv in it: DAgger's collector sits above it and swaps in the learner's
    action on some steps, while the saved trajectories keep the expert's label, so the record
    tells which transitions the labelled action drove (module docstring).
    """

    def __init__(self, venv: VecEnv) -> None:
        if not isinstance(venv, VecEnv):
            raise TypeError(
                "RecordExecutedActions wraps an SB3 VecEnv (e.g. DummyVecEnv([lambda: env])), "
                f"got {type(venv).__name__}"
            )
        super().__init__(venv)
        self._actions: np.ndarray | None = None

    def reset(self) -> Any:
        return self.venv.reset()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.array(actions, copy=True)
        self.venv.step_async(actions)

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        assert self._actions is not None, "step_wait before step_async"
        for info, action in zip(infos, self._actions, strict=True):
            info[EXECUTED_ACTION_KEY] = np.asarray(action, dtype=np.float64).reshape(-1).tolist()
        return obs, rewards, dones, infos


class _BCLogHooks(TrainingHooks):
    """``BC.train``'s callbacks, stop after ``n_batches`` and logging, as training hooks."""

    def __init__(
        self,
        trainer: ImitationTrainer,
        n_batches: int | None,
        on_epoch_end: Callable[[], None] | None,
        on_batch_end: Callable[[], None] | None,
        log_interval: int,
        rollout_stats: Callable[..., Mapping[str, float]],
    ) -> None:
        self.trainer = trainer
        self.n_batches = n_batches
        self.on_epoch_end_fn = on_epoch_end
        self.on_batch_end_fn = on_batch_end
        self.log_interval = log_interval
        self.rollout_stats = rollout_stats
        self.epoch = 0
        self.samples = 0
        self.batch_size = 0
        self.n_transitions = 0

    def on_training_start(self, info: dict[str, int]) -> None:
        self.batch_size = info["batch_size"]
        self.n_transitions = info["n_transitions"]
        self.steps_per_epoch = info["steps_per_epoch"]

    def on_epoch_start(self, epoch: int) -> None:
        self.epoch = epoch - 1  # imitation counts epochs from 0

    def on_step(self, steps: int, parts: dict[str, torch.Tensor]) -> bool:
        batch_in_epoch = (steps - 1) % self.steps_per_epoch
        rows = min(self.batch_size, self.n_transitions - batch_in_epoch * self.batch_size)
        self.samples += rows
        batch_num = steps - 1
        if batch_num % self.log_interval == 0:
            self._log(batch_num, rows, parts)
        if self.on_batch_end_fn is not None:
            self.on_batch_end_fn()
        # Not learn_from_demos(gradient_steps=): stopping here skips the last epoch's
        # on_epoch_end, as imitation's batch iterator does when n_batches runs out.
        return self.n_batches is None or steps < self.n_batches

    def _log(self, batch_num: int, rows: int, parts: dict[str, torch.Tensor]) -> None:
        trainer = self.trainer
        logger = trainer.logger
        logger.record("batch_size", rows)
        logger.record("bc/epoch", self.epoch)
        logger.record("bc/batch", batch_num)
        logger.record("bc/samples_so_far", self.samples)
        for key, value in parts.items():
            logger.record(f"bc/{key}", float(value.detach()))
        with torch.no_grad():
            l2_norm = sum(float(p.square().sum()) for p in trainer.policy.parameters()) / 2
        logger.record("bc/l2_norm", l2_norm)
        for key, stat in self.rollout_stats(trainer.policy, trainer.rng).items():
            if "return" in key and "monitor" not in key:
                logger.record("rollout/" + key, stat)
        logger.dump(trainer._tensorboard_step)
        trainer._tensorboard_step += 1

    def on_epoch_end(self, entry: dict[str, float]) -> None:
        if self.on_epoch_end_fn is not None:
            self.on_epoch_end_fn()


class ImitationTrainer(imitation_bc.BC):
    """imitation's ``BC`` interface around an sb3_decil policy (module docstring).

    Args:
        observation_space, action_space: the env's spaces; the policy's must equal them.
        rng: numpy Generator; each ``train`` call draws its training seed from it.
        policy: any sb3_decil :class:`~sb3_decil.policies.base.ImitationPolicy` (default:
            ``DeCIL`` with default settings); it is the trained ``.policy``.
        demonstrations: optional: Demos, or anything
            :meth:`~sb3_decil.data.demos.Demos.from_imitation` takes.
        batch_size: transitions per gradient step (default 32, imitation's; capped at the
            data size). ``minibatch_size`` must be None or equal to it (no accumulation).
        device: where the policy trains (``"auto"``: CUDA when available).
        custom_logger: imitation's ``HierarchicalLogger``; None makes imitation's default
            (which writes under the temp folder).

    ``optimizer_cls``, ``optimizer_kwargs``, ``ent_weight`` and ``l2_weight`` exist for
    imitation's signature only: the policy brings its loss and optimizer (``learning_rate``,
    ``weight_decay`` hyperparameters), so anything but None raises ``ValueError``. Each
    ``train`` call builds fresh optimizers, as ``learn_from_demos`` does.
    """

    _logger: imitation_logger.HierarchicalLogger | None  # logger's store; None after unpickling

    def __init__(
        self,
        *,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        rng: np.random.Generator,
        policy: ImitationPolicy | None = None,
        demonstrations: Any = None,
        batch_size: int = 32,
        minibatch_size: int | None = None,
        optimizer_cls: Any = None,
        optimizer_kwargs: Mapping[str, Any] | None = None,
        ent_weight: float | None = None,
        l2_weight: float | None = None,
        device: str | torch.device = "auto",
        custom_logger: imitation_logger.HierarchicalLogger | None = None,
    ) -> None:
        ignored = {
            "optimizer_cls": optimizer_cls,
            "optimizer_kwargs": optimizer_kwargs,
            "ent_weight": ent_weight,
            "l2_weight": l2_weight,
        }
        given = [name for name, value in ignored.items() if value is not None]
        if given:
            raise ValueError(
                f"ImitationTrainer does not take {given}: the sb3_decil policy brings its own "
                "loss and optimizer; set learning_rate / weight_decay on the policy"
            )
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if minibatch_size not in (None, batch_size):
            raise ValueError(
                f"minibatch_size must be None or batch_size ({batch_size}), got "
                f"{minibatch_size}: ImitationTrainer does not accumulate gradients"
            )
        if policy is None:
            policy = DeCIL(observation_space, action_space, device=device)
        if not isinstance(policy, ImitationPolicy):
            raise TypeError(
                "policy must be an sb3_decil policy (DeCIL, BC, ...); for SB3 "
                f"ActorCriticPolicies use imitation's own bc.BC; got {type(policy).__name__}"
            )
        if policy.observation_space != observation_space or policy.action_space != action_space:
            raise SpaceMismatchError(
                f"the policy's spaces ({policy.observation_space}, {policy.action_space}) differ "
                f"from the given ones ({observation_space}, {action_space})"
            )
        if not isinstance(rng, np.random.Generator):
            raise TypeError(
                f"rng must be a numpy Generator (np.random.default_rng(seed)), got {rng!r}"
            )
        self.batch_size = batch_size
        self.minibatch_size = batch_size
        self.observation_space = observation_space
        self.action_space = action_space
        self.rng = rng
        self._policy = policy.to(get_device(device))
        self._demos: Demos | None = None
        self._tensorboard_step = 0
        self.training_log: list[dict[str, float]] = []
        """The per-epoch log of the last :meth:`train` call (what ``learn_from_demos``
        returns: ``epoch``, ``steps`` and the loss parts); empty before any."""
        imitation_base.DemonstrationAlgorithm.__init__(
            self, demonstrations=demonstrations, custom_logger=custom_logger
        )

    # ------------------------------------------------------------------ imitation's API
    @property
    def policy(self) -> ImitationPolicy:
        """The sb3_decil policy being trained (an SB3 ``BasePolicy``)."""
        return self._policy

    @property
    def logger(self) -> imitation_logger.HierarchicalLogger:
        if self._logger is None:  # after unpickling, made on first use
            self._logger = imitation_logger.configure()
        return self._logger

    @logger.setter
    def logger(self, value: imitation_logger.HierarchicalLogger) -> None:
        self._logger = value

    @property
    def demonstrations(self) -> Demos | None:
        """The current demonstrations as :class:`~sb3_decil.data.demos.Demos` (None before any
        were set)."""
        return self._demos

    def set_demonstrations(self, demonstrations: Any) -> None:
        """Replace the training data with ``demonstrations`` (Demos, or any form imitation's
        ``BC`` takes: :meth:`~sb3_decil.data.demos.Demos.from_imitation`); dims are checked
        against the spaces here."""
        demos = (
            demonstrations
            if isinstance(demonstrations, Demos)
            else Demos.from_imitation(demonstrations)
        )
        demos.check_spaces(self.observation_space, self.action_space)
        self._demos = demos

    def train(
        self,
        *,
        n_epochs: int | None = None,
        n_batches: int | None = None,
        on_epoch_end: Callable[[], None] | None = None,
        on_batch_end: Callable[[], None] | None = None,
        log_interval: int = 500,
        log_rollouts_venv: VecEnv | None = None,
        log_rollouts_n_episodes: int = 5,
        progress_bar: bool = True,
        reset_tensorboard: bool = False,
    ) -> None:
        """Train the policy on the demonstrations, with ``BC.train``'s arguments.

        Exactly one of ``n_epochs`` (passes over the data) and ``n_batches`` (gradient steps)
        is given. Every ``log_interval`` batches (from batch 0) the logger records
        ``batch_size``, ``bc/epoch``, ``bc/batch``, ``bc/samples_so_far``, ``bc/loss`` and the
        policy's other loss parts as ``bc/<name>``, ``bc/l2_norm``, and with
        ``log_rollouts_venv`` the ``rollout/return_*`` stats of ``log_rollouts_n_episodes``
        episodes, then dumps. ``on_epoch_end`` / ``on_batch_end`` take no arguments, as in
        imitation. Returns None, as ``bc.BC.train`` does; ``learn_from_demos``'s per-epoch log
        is kept as :attr:`training_log`.
        """
        if (n_epochs is None) == (n_batches is None):
            raise ValueError("Must provide exactly one of `n_epochs` and `n_batches` arguments.")
        if self._demos is None:
            raise RuntimeError("no demonstrations: pass demonstrations= or set_demonstrations")
        if log_interval < 1:
            raise ValueError(f"log_interval must be >= 1, got {log_interval}")
        if reset_tensorboard:
            self._tensorboard_step = 0
        if n_epochs is None:
            batches = positive_int("n_batches", n_batches)
            steps_per_epoch = math.ceil(len(self._demos) / min(self.batch_size, len(self._demos)))
            n_epochs = math.ceil(batches / steps_per_epoch)
        hooks = _BCLogHooks(
            self,
            n_batches,
            on_epoch_end,
            on_batch_end,
            log_interval,
            imitation_bc.RolloutStatsComputer(log_rollouts_venv, log_rollouts_n_episodes),
        )
        self.training_log = self.policy.learn_from_demos(
            self._demos,
            n_epochs=n_epochs,
            batch_size=self.batch_size,
            seed=int(self.rng.integers(2**31 - 1)),
            progress_bar=progress_bar,
            callback=hooks,
        )

    # ------------------------------------------------------------------ pickling (DAgger)
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_logger", None)  # open files; DAgger reattaches its logger
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._logger = None


def reconstruct_dagger_trainer(
    scratch_dir: str | os.PathLike,
    venv: VecEnv,
    custom_logger: imitation_logger.HierarchicalLogger | None = None,
    device: str | torch.device = "auto",
) -> Any:
    """imitation's ``dagger.reconstruct_trainer`` for torch >= 2.6.

    Loads ``scratch_dir/checkpoint-latest.pt`` (written by ``DAggerTrainer.save_trainer``) and
    reattaches ``venv`` and the logger. imitation's own version fails there with any trainer,
    since ``torch.load`` now defaults to ``weights_only=True``. The checkpoint is a pickle:
    load only files you trust.
    """
    path = os.path.join(os.fspath(scratch_dir), "checkpoint-latest.pt")
    logger = custom_logger or imitation_logger.configure()
    # Unpickling a DAggerTrainer calls imitation's logger.configure(), which makes a folder in
    # the temp dir; hand it the logger instead while loading.
    configure = imitation_logger.configure
    imitation_logger.configure = lambda *args, **kwargs: logger
    try:
        trainer = torch.load(path, map_location=get_device(device), weights_only=False)
    finally:
        imitation_logger.configure = configure
    trainer.venv = venv
    trainer.logger = logger
    return trainer
