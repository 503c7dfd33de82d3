"""``ImitationPolicy``: what every sb3_decil method shares.

A subclass only builds its networks (``_build``), defines its loss (``compute_loss``) and its
inference in normalized units (``_act``). Normalizers, input checks, training, ``predict`` and
checkpoints live here, once.
"""

from __future__ import annotations

import inspect
import os
from abc import abstractmethod
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import get_device

from sb3_decil import checkpoint
from sb3_decil.demos import Demos
from sb3_decil.errors import CheckpointError, SpaceMismatchError
from sb3_decil.nn import Normalizer
from sb3_decil.training import Batch, EpochCallback, train

PolicyT = TypeVar("PolicyT", bound="ImitationPolicy")

POLICY_CLASSES: dict[str, type[ImitationPolicy]] = {}
"""Every concrete policy class by name, filled on subclassing; used by ``load_policy``."""


def _check_box(space: spaces.Space, what: str) -> int:
    """Return the dim of a 1-D Box space or raise a clear error."""
    if not isinstance(space, spaces.Box):
        raise SpaceMismatchError(
            f"sb3_decil supports only gymnasium.spaces.Box {what} spaces (continuous vectors); "
            f"got {type(space).__name__}: {space}"
        )
    if len(space.shape) != 1:
        raise SpaceMismatchError(
            f"sb3_decil supports only 1-D Box {what} spaces; got shape {space.shape} "
            "(flatten it with gymnasium.wrappers.FlattenObservation)"
        )
    return int(space.shape[0])


class ImitationPolicy(BasePolicy):
    """Base class of sb3_decil policies: a Stable-Baselines3 ``BasePolicy`` trained from demos.

    Args:
        observation_space: 1-D Box.
        action_space: 1-D Box.
        hidden_dim: width of every hidden layer of the MLPs.
        n_layers: number of hidden ReLU layers (the paper: 4).
        learning_rate: Adam learning rate (the paper: 4e-4).
        weight_decay: Adam L2 weight decay (the paper: 1e-5).
        normalization: ``"standard"`` (mean/std with ``std_floor``), ``"paper"`` (the
            authors' ``(x - mu) / (std + 1e-8)``) or ``"none"``; see :class:`sb3_decil.nn.Normalizer`.
        std_floor: smallest std (raw units) used by ``"standard"`` normalization.
        seed: seeds weight initialization and, unless ``learn_from_demos`` gets its own, training.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``...
    """

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if not inspect.isabstract(cls):
            POLICY_CLASSES[cls.__name__] = cls

    _NOT_SAVED: ClassVar[tuple[str, ...]] = ("self", "observation_space", "action_space", "device")

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        *,
        hidden_dim: int = 256,
        n_layers: int = 4,
        learning_rate: float = 4e-4,
        weight_decay: float = 1e-5,
        normalization: str = "standard",
        std_floor: float = 1e-2,
        seed: int | None = None,
        device: torch.device | str = "auto",
    ) -> None:
        obs_dim = _check_box(observation_space, "observation")
        act_dim = _check_box(action_space, "action")
        super().__init__(observation_space, action_space, squash_output=False)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.hidden_dim, self.n_layers = hidden_dim, n_layers
        self.learning_rate, self.weight_decay = learning_rate, weight_decay
        self.normalization, self.std_floor, self.seed = normalization, std_floor, seed
        self.obs_normalizer = Normalizer(obs_dim, normalization, std_floor)
        self.action_normalizer = Normalizer(act_dim, normalization, std_floor)
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            self._build()
        self.to(get_device(device))
        self.set_training_mode(False)

    # ------------------------------------------------------------------ method hooks
    @abstractmethod
    def _build(self) -> None:
        """Create the method's networks (weights are initialized under the policy's seed)."""

    @abstractmethod
    def compute_loss(
        self, batch: Batch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Loss of a batch of normalized transitions ``obs`` (B, obs_dim), ``act`` (B, act_dim),
        ``next_obs`` (B, obs_dim). Returns the scalar to minimize and named parts to log
        (``"loss"`` included); ``generator`` is the only source of randomness allowed."""

    @abstractmethod
    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalized observations (B, obs_dim) -> normalized actions (B, act_dim)."""

    def _prepare(self, train_data: Batch) -> None:
        """Called once per training run after normalization; e.g. to set noise scales."""

    # ------------------------------------------------------------------ training
    def _tensors(self, demos: Demos) -> Batch:
        """Normalized transition tensors on the policy's device."""

        def to_device(array: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(array, dtype=torch.float32, device=self.device)

        with torch.no_grad():
            return {
                "obs": self.obs_normalizer(to_device(demos.observations)),
                "act": self.action_normalizer(to_device(demos.actions)),
                "next_obs": self.obs_normalizer(to_device(demos.next_observations)),
            }

    def learn_from_demos(
        self: PolicyT,
        demos: Demos,
        n_epochs: int | None = None,
        batch_size: int = 1024,
        val_demos: Demos | None = None,
        seed: int | None = None,
        progress_bar: bool = False,
        callback: EpochCallback | None = None,
    ) -> list[dict[str, float]]:
        """Fit the normalizers (first call only) and train on ``demos``.

        Args:
            demos: training transitions; their dims must match the policy's spaces.
            n_epochs: passes over the data; default: enough for 6000 gradient steps.
            batch_size: transitions per gradient step (capped at the data size).
            val_demos: held-out episodes whose losses are logged (e.g. from ``demos.split``).
            seed: training seed (batch order and noise); default: the policy's seed.
            progress_bar: show a tqdm bar over epochs.
            callback: called with each epoch's log entry; returning False stops training.

        Returns:
            One dict per epoch: ``epoch``, ``steps``, training losses, and ``val_*`` losses on
            the epochs where validation ran.
        """
        if not isinstance(demos, Demos):
            raise TypeError(f"demos must be a sb3_decil.Demos, got {type(demos).__name__}")
        for data in (demos, val_demos):
            if data is not None:
                data.check_spaces(self.observation_space, self.action_space)
        if not bool(self.obs_normalizer.fitted):
            self.obs_normalizer.fit(demos.states())
            self.action_normalizer.fit(demos.actions)
        train_data = self._tensors(demos)
        self._prepare(train_data)
        if seed is None:
            seed = (
                self.seed
                if self.seed is not None
                else int(np.random.SeedSequence().entropy % 2**31)
            )
        return train(
            self,
            train_data,
            None if val_demos is None else self._tensors(val_demos),
            n_epochs=n_epochs,
            batch_size=batch_size,
            seed=seed,
            progress_bar=progress_bar,
            callback=callback,
        )

    # ------------------------------------------------------------------ inference
    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Raw observations (B, obs_dim) -> raw actions (B, act_dim)."""
        return self.action_normalizer.unnormalize(self._act(self.obs_normalizer(observation)))

    def _check_observation(self, observation: Any) -> tuple[np.ndarray, bool]:
        """Return (float32 batch (B, obs_dim), was_batched) or raise ValueError."""
        array = np.asarray(observation)
        if array.dtype == object or not (
            np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
        ):
            raise ValueError(f"observation must be a real-valued array, got dtype {array.dtype}")
        if array.shape == (self.obs_dim,):
            batched = False
        elif array.ndim == 2 and array.shape[1] == self.obs_dim:
            batched = True
        else:
            raise ValueError(
                f"observation must have shape ({self.obs_dim},) or (n_envs, {self.obs_dim}), "
                f"got {array.shape}"
            )
        if not np.all(np.isfinite(array)):
            raise ValueError("observation contains NaN or inf")
        return array.reshape(-1, self.obs_dim).astype(np.float32), batched

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Actions for one observation (obs_dim,) or a batch (n_envs, obs_dim), as in SB3.

        Actions are clipped to the action space's bounds. ``state`` and ``episode_start``
        are accepted for SB3 compatibility (these policies are not recurrent).
        """
        if not bool(self.obs_normalizer.fitted):
            raise RuntimeError(
                f"{type(self).__name__} is not trained yet: call learn_from_demos first"
            )
        batch, batched = self._check_observation(observation)
        self.set_training_mode(False)
        with torch.no_grad():
            actions = self._predict(torch.as_tensor(batch, device=self.device), deterministic)
        actions = actions.cpu().numpy().reshape(-1, self.act_dim)
        actions = np.clip(actions, self.action_space.low, self.action_space.high)
        return (actions if batched else actions[0]), state

    # ------------------------------------------------------------------ persistence
    def _get_constructor_parameters(self) -> dict[str, Any]:
        """Constructor keyword arguments of every class in the MRO, read back from the
        same-named attributes (JSON-able)."""
        names: list[str] = []
        for klass in type(self).__mro__:
            if klass is BasePolicy:
                break
            for name, parameter in inspect.signature(klass.__init__).parameters.items():
                if parameter.kind is parameter.KEYWORD_ONLY and name not in self._NOT_SAVED + tuple(
                    names
                ):
                    names.append(name)
        return {name: getattr(self, name) for name in names}

    def save(self, path: str | os.PathLike) -> None:
        """Write one atomic safetensors file (weights, normalizers, arguments, spaces)."""
        checkpoint.write_checkpoint(
            path,
            dict(self.state_dict()),
            {
                "class": type(self).__name__,
                "kwargs": self._get_constructor_parameters(),
                "observation_space": checkpoint.space_to_json(self.observation_space),
                "action_space": checkpoint.space_to_json(self.action_space),
            },
        )

    @classmethod
    def load(
        cls: type[PolicyT],
        path: str | os.PathLike,
        device: torch.device | str = "auto",
        env: Any | None = None,
    ) -> PolicyT:
        """Load a policy saved with :meth:`save`; no pickle is executed.

        With ``env`` (a Gymnasium env or SB3 VecEnv), its spaces must match the policy's.
        Raises :class:`CheckpointError` for files that are not ours, corrupt or of another
        format version or class.
        """
        device = get_device(device)
        tensors, header = checkpoint.read_checkpoint(path, device=device)
        class_name = header.get("class")
        policy_class = POLICY_CLASSES.get(class_name)
        if policy_class is None:
            raise CheckpointError(f"{path} holds an unknown policy class {class_name!r}")
        if not issubclass(policy_class, cls):
            raise CheckpointError(
                f"{path} holds a {class_name} policy, not a {cls.__name__}; use "
                "sb3_decil.load_policy to load any policy"
            )
        try:
            policy = policy_class(
                checkpoint.space_from_json(header["observation_space"]),
                checkpoint.space_from_json(header["action_space"]),
                device=device,
                **header["kwargs"],
            )
            policy.load_state_dict(tensors, strict=True)
        except (KeyError, TypeError, ValueError, RuntimeError) as error:
            raise CheckpointError(
                f"{path} does not describe a valid {class_name}: {error}"
            ) from error
        if env is not None:
            checkpoint.check_spaces_match(
                policy.observation_space,
                policy.action_space,
                env.observation_space,
                env.action_space,
            )
        return policy


def load_policy(
    path: str | os.PathLike, device: torch.device | str = "auto", env: Any | None = None
) -> ImitationPolicy:
    """Load any sb3_decil policy; its class is read from the file."""
    return ImitationPolicy.load(path, device=device, env=env)
