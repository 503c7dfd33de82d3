"""``ImitationPolicy``: what every sb3_decil method shares, and the registry of policy classes.

A method declares its :class:`~sb3_decil.policies.hyperparameters.Hyperparameters`, builds its
networks (``_build``), defines its loss (``compute_loss``) and its inference in normalized
units (``_act``). Normalizers, input checks, ``predict`` and checkpoints live here, once;
``learn_from_demos`` is the entry point to :func:`sb3_decil.trainer.fit`.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import warnings
from abc import abstractmethod
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, TypeVar, cast

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.utils import get_device

import sb3_decil.checkpoint as checkpoint
import sb3_decil.export as export
import sb3_decil.trainer as trainer
from sb3_decil.checkpoint import SAFETENSORS_DTYPES
from sb3_decil.data.batch import TransitionBatch
from sb3_decil.data.demos import Demos, to_numpy
from sb3_decil.deploy import GraphLayout, StateArray, all_finite, episode_starts, state_arrays
from sb3_decil.errors import (
    CheckpointError,
    DeviceError,
    HyperparameterError,
    MethodOutputError,
    SaveError,
    SpaceMismatchError,
    env_id_problem,
    is_int,
    short_repr,
)
from sb3_decil.files import as_path, read_head, starts_like_safetensors
from sb3_decil.nn import Normalizer
from sb3_decil.policies.hyperparameters import Hyperparameters
from sb3_decil.policies.hyperparameters import Hyperparameters as _Hyperparameters
from sb3_decil.spaces import (
    box_bounds_problem,
    check_spaces_match,
    space_from_json,
    space_to_json,
    warn_if_vec_normalize,
)
from sb3_decil.training import Batch, EpochCallback, TrainingHooks

PolicyT = TypeVar("PolicyT", bound="ImitationPolicy")

POLICY_CLASSES: dict[str, type[ImitationPolicy]] = {}
"""Every concrete policy class by its :attr:`ImitationPolicy.registry_name`, filled on
subclassing; :func:`load_policy` reads the class from a checkpoint through it."""

BUILTIN_PREFIX = "sb3_decil."

INSTANCE_ATTRIBUTES = {
    *("observation_space", "action_space", "obs_dim", "act_dim", "discrete_actions", "env_id"),
    *("obs_normalizer", "action_normalizer", "optimizer", "training", "normalize_images"),
    *("optimizer_class", "optimizer_kwargs", "device"),
    *("features_extractor", "features_extractor_class", "features_extractor_kwargs"),
}
"""What every policy sets on itself (here, in SB3's BasePolicy and in torch's Module) or takes
besides its settings (``device``): no hyperparameter may take these names."""


def _registry_name(cls: type) -> str:
    """``sb3_decil.<Class>`` for the package's own classes (stable across internal moves),
    ``<module>.<qualname>`` for everyone else's."""
    if cls.__module__.startswith(BUILTIN_PREFIX):
        return BUILTIN_PREFIX + cls.__qualname__
    return f"{cls.__module__}.{cls.__qualname__}"


def policy_class(name: str) -> type[ImitationPolicy]:
    """The registered class named ``name``: a registry name, or a built-in's bare class name
    in any case (``"DeCIL"``, ``"decil"``; what checkpoints of format 1 before 0.2 store)."""
    if name in POLICY_CLASSES:
        return POLICY_CLASSES[name]
    builtins = {
        key[len(BUILTIN_PREFIX) :].lower(): cls
        for key, cls in POLICY_CLASSES.items()
        if key.startswith(BUILTIN_PREFIX)
    }
    if name.lower() in builtins:
        return builtins[name.lower()]
    raise KeyError(name)


def builtin_policy_names() -> list[str]:
    """The bare names of the package's own policy classes, sorted."""
    return sorted(k[len(BUILTIN_PREFIX) :] for k in POLICY_CLASSES if k.startswith(BUILTIN_PREFIX))


def _check_box(space: spaces.Space, what: str) -> int:
    """Return the dim of a 1-D Box space or raise a clear error."""
    if not isinstance(space, spaces.Box):
        fix = (
            "wrap the env in gymnasium.wrappers.FlattenObservation, which makes one Box of "
            "Dict, Tuple and (one-hot) Discrete observations"
            if what == "observation"
            else "use a Box action space, or Discrete with BC, DeCIL or NoisyBC"
        )
        raise SpaceMismatchError(
            f"sb3_decil supports only gymnasium.spaces.Box {what} spaces (continuous vectors); "
            f"got {type(space).__name__}: {space} ({fix})"
        )
    if len(space.shape) != 1:
        fix = (
            "flatten it with gymnasium.wrappers.FlattenObservation"
            if what == "observation"
            else "wrap the env in a gymnasium.ActionWrapper whose action_space is the flat "
            f"Box of {int(np.prod(space.shape))} dims and whose action() reshapes to "
            f"{space.shape}"
        )
        raise SpaceMismatchError(
            f"sb3_decil supports only 1-D Box {what} spaces; got shape {space.shape} ({fix})"
        )
    if space.shape[0] < 1:
        raise SpaceMismatchError(f"the {what} space has no dims: {space}")
    if not np.issubdtype(space.dtype, np.floating):
        raise SpaceMismatchError(f"the {what} space must have a float dtype, got {space}")
    problem = box_bounds_problem(
        np.asarray(space.low, np.float64), np.asarray(space.high, np.float64), space.dtype
    )
    if problem is not None:
        raise SpaceMismatchError(f"the {what} space has {problem}: {space}")
    return int(space.shape[0])


def discrete_policy_names() -> list[str]:
    """The bare names of the package's policy classes that take Discrete action spaces."""
    return [
        name
        for name in builtin_policy_names()
        if POLICY_CLASSES[BUILTIN_PREFIX + name].supports_discrete_actions
    ]


def _check_action_space(cls: type[ImitationPolicy], space: spaces.Space) -> int:
    """The number of action outputs of ``cls``'s networks for ``space``: a 1-D Box's dim, or a
    Discrete space's ``n`` (one logit per action) where ``cls`` supports it; else a clear
    :class:`SpaceMismatchError`."""
    names = discrete_policy_names()
    supported = " or ".join([", ".join(names[:-1]), names[-1]] if len(names) > 1 else names)
    if isinstance(space, spaces.Discrete):
        if not cls.supports_discrete_actions:
            raise SpaceMismatchError(
                f"{cls.__name__} supports only gymnasium.spaces.Box action spaces; got "
                f"Discrete: {space}. The policies that take Discrete actions (logits and "
                f"cross-entropy) are {supported}"
            )
        return int(space.n)
    if isinstance(space, spaces.MultiDiscrete | spaces.MultiBinary):
        raise SpaceMismatchError(
            f"{type(space).__name__} action spaces are not supported; got {space}. Wrap the env "
            "in a gymnasium.ActionWrapper whose action_space is one Discrete space of every "
            f"combination (Discrete(prod(nvec))) and train {supported} on it, or use a Box space"
        )
    return _check_box(space, "action")


OWN_OPTIMIZER_SETTINGS = ("params", "lr", "weight_decay")
"""Adam's arguments that ``optimizer_kwargs`` may not hold (the parameters, and the
``learning_rate`` and ``weight_decay`` hyperparameters)."""


def _checked_optimizer_kwargs(kwargs: Any) -> dict[str, Any]:
    """``optimizer_kwargs`` as a new dict, or :class:`HyperparameterError` unless it is None or a
    dict of Adam's keyword arguments (other than :data:`OWN_OPTIMIZER_SETTINGS`) that Adam
    accepts (tried on a probe parameter)."""
    if kwargs is None:
        return {}
    if not isinstance(kwargs, dict) or not all(isinstance(key, str) for key in kwargs):
        raise HyperparameterError(
            f"optimizer_kwargs must be a dict of torch.optim.Adam's keyword arguments, got "
            f"{short_repr(kwargs)}"
        )
    accepted = set(inspect.signature(torch.optim.Adam).parameters) - set(OWN_OPTIMIZER_SETTINGS)
    unknown = sorted(set(kwargs) - accepted)
    if unknown:
        hint = (
            " (learning_rate and weight_decay are hyperparameters of their own)"
            if set(unknown) & set(OWN_OPTIMIZER_SETTINGS)
            else ""
        )
        raise HyperparameterError(
            f"optimizer_kwargs holds {unknown}, not among torch.optim.Adam's settings "
            f"{sorted(accepted)}{hint}"
        )
    try:
        torch.optim.Adam([torch.zeros(1, requires_grad=True)], **kwargs)
    except (TypeError, ValueError, RuntimeError) as error:
        raise HyperparameterError(
            f"torch.optim.Adam refuses optimizer_kwargs {short_repr(kwargs)}: {error}"
        ) from None
    return dict(kwargs)


def resolve_device(device: torch.device | str) -> torch.device:
    """SB3's ``get_device`` ("auto": CUDA when available, else CPU), warning when CUDA was asked
    for by name but is not available (SB3 falls back to the CPU silently)."""
    try:
        resolved = get_device(device)
    except (RuntimeError, TypeError) as error:
        raise DeviceError(
            f"unknown device {device!r}: use 'auto', 'cpu', 'cuda' or 'cuda:N'"
        ) from error
    asked_for_cuda = device != "auto" and torch.device(device).type == "cuda"
    if asked_for_cuda and resolved.type != "cuda":
        warnings.warn(
            f"device {str(device)!r} asked for, but CUDA is not available: using the CPU",
            stacklevel=3,
        )
    return resolved


def _check_reachable(device: torch.device) -> None:
    """Raise :class:`~sb3_decil.errors.DeviceError` when ``device`` is CUDA and this torch
    has no usable CUDA device of that index."""
    if device.type != "cuda":
        return
    if not torch.cuda.is_available():
        raise DeviceError(
            f"cannot move the policy to {str(device)!r}: CUDA is not available to this torch "
            "(torch.cuda.is_available() is False); device='auto' uses a GPU when there is one"
        )
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise DeviceError(
            f"cannot move the policy to {str(device)!r}: this machine has "
            f"{torch.cuda.device_count()} CUDA device(s)"
        )


def tensor_of(array: np.ndarray, device: torch.device) -> torch.Tensor:
    """A float32 ``array`` as a tensor on ``device``; on CPU a view of it (no copy) unless it
    is read-only (imitation's Transitions, which torch warns about) or not C-contiguous."""
    if device.type != "cpu":
        return torch.as_tensor(array, device=device)
    if not (array.flags.writeable and array.flags.c_contiguous):
        array = np.array(array, order="C")
    return torch.from_numpy(array)


class _Setting:
    """A hyperparameter read as a policy attribute: ``policy.<name>`` is
    ``policy.hyperparameters.<name>`` (a submodule of the same name, such as DART's
    ``learner``, comes first); assigning it raises ``AttributeError``."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __get__(self, policy: Any, owner: type | None = None) -> Any:
        if policy is None:
            return self
        submodule = policy.__dict__.get("_modules", {}).get(self.name)
        if submodule is not None:
            return submodule
        return getattr(policy.hyperparameters, self.name)

    def __set__(self, policy: Any, value: Any) -> None:
        hint = (
            "use set_inference(...)"
            if self.name == "inference" and hasattr(policy, "set_inference")
            else f"build a new {type(policy).__name__}(..., {self.name}=...)"
        )
        raise AttributeError(
            f"{self.name} is a hyperparameter, fixed when the policy is built (see "
            f"policy.hyperparameters): {hint}"
        )


class ImitationPolicy(BasePolicy):
    """Base class of sb3_decil policies: a Stable-Baselines3 ``BasePolicy`` trained from demos.

    ``Policy(observation_space, action_space, *, device="auto", optimizer_kwargs=None,
    **hyperparameters)``: the observation space is a 1-D Box, the action space a 1-D Box or,
    for the classes with :attr:`supports_discrete_actions` (BC, NoisyBC, DeCIL), a Discrete
    space; the keyword arguments are the fields of the class's ``Hyperparameters`` (a
    :class:`~sb3_decil.policies.hyperparameters.Hyperparameters` subclass; validated on
    construction, readable as read-only attributes and as ``policy.hyperparameters``);
    ``device`` is ``"auto"`` (CUDA when available), ``"cpu"``...; ``optimizer_kwargs`` (default
    None) go to the training's ``torch.optim.Adam`` (e.g. ``{"fused": True}``), a setting of
    this object that checkpoints do not store.
    """

    Hyperparameters: ClassVar[type[Hyperparameters]] = Hyperparameters
    registry_name: ClassVar[str]
    """The name checkpoints record the class by (set on subclassing), ``sb3_decil.<Class>`` for
    the package's own classes and ``<module>.<qualname>`` for others."""
    supports_discrete_actions: ClassVar[bool] = False
    """Whether the class takes a Discrete action space (its loss calls
    ``TransitionBatch.action_loss`` on its action outputs and ``_act`` returns logits). Not
    inherited: each class that supports it says so itself."""
    __signature__: ClassVar[inspect.Signature]
    # the shared settings' types, for the attributes that read them (``self.hidden_dim``)
    hidden_dim: int
    n_layers: int
    learning_rate: float
    weight_decay: float
    normalization: str
    std_floor: float
    seed: int | None
    _device: torch.device

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.registry_name = _registry_name(cls)
        cls.supports_discrete_actions = bool(cls.__dict__.get("supports_discrete_actions", False))
        cls.Hyperparameters.check_declaration(cls.__qualname__, INSTANCE_ATTRIBUTES)
        cls.__signature__ = _signature(cls)
        for name in cls.Hyperparameters.names():
            if not isinstance(inspect.getattr_static(cls, name, _Setting(name)), _Setting):
                raise TypeError(
                    f"{cls.__qualname__}'s hyperparameter {name!r} hides an attribute of the "
                    "same name: rename the setting"
                )
            setattr(cls, name, _Setting(name))
        if inspect.isabstract(cls):
            return
        previous = POLICY_CLASSES.get(cls.registry_name)
        if previous is None and cls.registry_name.startswith(BUILTIN_PREFIX):
            # bare built-in names are looked up in any case (CLI --method, old checkpoints)
            previous = next(
                (
                    other
                    for name, other in POLICY_CLASSES.items()
                    if name.startswith(BUILTIN_PREFIX) and name.lower() == cls.registry_name.lower()
                ),
                None,
            )
        if previous is not None and (previous.__module__, previous.__qualname__) != (
            cls.__module__,
            cls.__qualname__,
        ):
            raise TypeError(
                f"a policy class named {previous.registry_name!r} is already registered "
                f"({previous.__module__}.{previous.__qualname__}); give {cls.__qualname__} "
                "another name"
            )
        POLICY_CLASSES[cls.registry_name] = cls  # a re-run definition replaces itself

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        *,
        device: torch.device | str = "auto",
        optimizer_kwargs: dict[str, Any] | None = None,
        **hyperparameters: Any,
    ) -> None:
        obs_dim = _check_box(observation_space, "observation")
        act_dim = _check_action_space(type(self), action_space)
        config = self.Hyperparameters.from_dict(hyperparameters)
        super().__init__(
            observation_space,
            action_space,
            squash_output=False,
            optimizer_kwargs=_checked_optimizer_kwargs(optimizer_kwargs),
        )
        self._hyperparameters = config
        self.obs_dim, self.act_dim = obs_dim, act_dim
        """``act_dim``: the networks' action outputs, the Box's dim or a Discrete space's ``n``
        (one logit per action)."""
        self.discrete_actions = isinstance(action_space, spaces.Discrete)
        self._action_start = (
            int(action_space.start) if isinstance(action_space, spaces.Discrete) else 0
        )
        self._sampling_seed = config.seed
        self._sampling_generators: dict[torch.device, torch.Generator] = {}
        self._warned_untrained = False
        self.env_id: str | None = None
        """Gymnasium id of the env the policy is for, when known (None otherwise). The first
        training takes it from its demos (``Demos.env_id``, recorded where they were collected)
        and ``sb3-decil train`` from the env it trains for; ``save`` records it and
        ``sb3-decil eval`` defaults to it."""
        self.obs_normalizer = Normalizer(obs_dim, config.normalization, config.std_floor)
        self.action_normalizer = Normalizer(act_dim, config.normalization, config.std_floor)
        with torch.random.fork_rng(devices=[]):  # the caller's global generator is untouched
            if config.seed is None:
                torch.seed()  # fresh entropy: the fork would give every build the same weights
            else:
                torch.manual_seed(config.seed)
            self._build()
        self.to(resolve_device(device))
        self.set_training_mode(False)

    @property
    def hyperparameters(self) -> _Hyperparameters:  # (the class attribute shadows the name)
        """The validated settings (an instance of the class's ``Hyperparameters``), fixed when
        the policy is built; each is also a read-only attribute (``policy.hidden_dim``)."""
        return self._hyperparameters

    @hyperparameters.setter
    def hyperparameters(self, value: Any) -> None:
        raise AttributeError(
            "policy.hyperparameters is fixed when the policy is built: build a new "
            f"{type(self).__name__}(...) with other settings"
            + (", or use set_inference(...)" if hasattr(self, "set_inference") else "")
        )

    @property
    def device(self) -> torch.device:
        """The device of the policy's tensors, as the last move (``to``, ``cuda``, ...) left
        them (SB3's ``device`` walks every parameter on each read)."""
        return self._device

    def to(self, *args: Any, **kwargs: Any) -> Any:
        """``torch.nn.Module.to``; raises :class:`~sb3_decil.errors.DeviceError` for a device
        this torch cannot reach (CUDA where it is not available) before any tensor moves."""
        try:
            device = torch._C._nn._parse_to(*args, **kwargs)[0]
        except (RuntimeError, TypeError) as error:
            raise DeviceError(f"policy.to() cannot read {short_repr(args)}: {error}") from None
        if device is not None:
            _check_reachable(device)
        return super().to(*args, **kwargs)

    def cuda(self, device: int | torch.device | None = None) -> Any:
        """``torch.nn.Module.cuda``, with :meth:`to`'s check."""
        index_or_device = torch.device("cuda", device) if isinstance(device, int) else device
        _check_reachable(torch.device(index_or_device or "cuda"))
        return super().cuda(device)

    def _apply(self, fn: Callable[..., Any], recurse: bool = True) -> Any:
        # every move of the tensors runs through Module._apply: note where they now are
        result = super()._apply(fn, recurse)
        self._device = self.obs_normalizer.mean.device
        return result

    # ------------------------------------------------------------------ method hooks
    @abstractmethod
    def _build(self) -> None:
        """Create the method's networks (weights are initialized under the policy's seed)."""

    @abstractmethod
    def compute_loss(
        self, batch: Any, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Loss of a batch of normalized transitions (rows of what :meth:`to_batch` returns: a
        :class:`~sb3_decil.data.batch.TransitionBatch` unless the method has its own batch
        type). Returns the scalar to minimize and named parts to log (``"loss"`` included);
        ``generator`` is the only source of randomness."""

    @abstractmethod
    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalized observations (B, obs_dim) -> normalized actions (B, act_dim), or logits
        (B, n) for a Discrete action space."""

    def _prepare(self, train_data: Any) -> None:
        """Called once per training run after normalization; e.g. to set noise scales."""

    def configure_optimizers(self) -> list[torch.optim.Optimizer]:
        """The optimizers of one training run: one Adam over every parameter by default, with
        the policy's ``optimizer_kwargs``."""
        return [
            torch.optim.Adam(
                self.parameters(),
                lr=self.learning_rate,
                weight_decay=self.weight_decay,
                **self.optimizer_kwargs,
            )
        ]

    # ------------------------------------------------------------------ training
    def to_batch(self, demos: Demos) -> Batch[Any]:
        """``demos`` as normalized tensors on the policy's device; Discrete actions become
        int64 class indices (B,) in [0, n)."""

        def to_device(array: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(array, dtype=torch.float32, device=self.device)

        executed = demos.action_executed
        with torch.no_grad():
            if self.discrete_actions:
                act = torch.as_tensor(
                    demos.actions - self._action_start, dtype=torch.int64, device=self.device
                )
            else:
                act = self.action_normalizer(to_device(demos.actions))
            return TransitionBatch(
                obs=self.obs_normalizer(to_device(demos.observations)),
                act=act,
                next_obs=self.obs_normalizer(to_device(demos.next_observations)),
                action_executed=None
                if executed is None or executed.all()
                else torch.as_tensor(executed, device=self.device),
            )

    def learn_from_demos(
        self: PolicyT,
        demos: Demos | Any,
        n_epochs: int | None = None,
        batch_size: int = 1024,
        val_demos: Demos | Any | None = None,
        seed: int | None = None,
        progress_bar: bool = False,
        callback: EpochCallback | BaseCallback | list[BaseCallback] | TrainingHooks | None = None,
        gradient_steps: int | None = None,
    ) -> list[dict[str, float]]:
        """Fit the normalizers (first call only) and train on ``demos``.

        Args:
            demos: training transitions (Demos, or imitation's Trajectory list or Transitions);
                their dims must match the policy's spaces.
            n_epochs: passes over the data; default: enough for 6000 gradient steps.
            batch_size: transitions per gradient step (capped at the data size).
            val_demos: held-out episodes whose losses are logged (e.g. from ``demos.split``).
            seed: training seed (batch order and noise); default: the policy's seed.
            progress_bar: show a tqdm bar over epochs.
            callback: an SB3 ``BaseCallback`` (``EvalCallback``, ``CheckpointCallback``,
                ``CallbackList``, ...; see :mod:`sb3_decil.callbacks`: ``num_timesteps`` counts
                gradient steps) or a list of them, or a function called with each epoch's log
                entry (returning False stops training), or
                :class:`~sb3_decil.training.TrainingHooks`.
            gradient_steps: the budget in gradient steps instead of ``n_epochs`` (not both).

        Returns:
            A list of dicts, one per epoch, with ``epoch``, ``steps``, training losses, and
            ``val_*`` losses on the epochs where validation ran.
        """
        return trainer.fit(
            self,
            demos,
            n_epochs=n_epochs,
            batch_size=batch_size,
            val_demos=val_demos,
            seed=seed,
            progress_bar=progress_bar,
            callback=callback,
            gradient_steps=gradient_steps,
        )

    @property
    def is_fitted(self) -> bool:
        """Whether the normalizers are fitted (by the first training, or a loaded checkpoint)."""
        return self.obs_normalizer.is_fitted

    def fit_normalizers(self, demos: Demos) -> None:
        """Fit the observation and action normalizers on ``demos`` (the trainer calls it on
        the first training only); Discrete actions are not normalized (the action normalizer
        stays the identity)."""
        self.obs_normalizer.fit(demos.states())
        if not self.discrete_actions:
            self.action_normalizer.fit(demos.actions)

    def evaluate_actions(self, obs: torch.Tensor, actions: torch.Tensor) -> Any:
        """Not available: what imitation's ``bc.BC`` calls for a log-likelihood loss."""
        raise NotImplementedError(
            f"{type(self).__name__} has no action distribution to evaluate (imitation's bc.BC "
            "needs one): train it with sb3_decil.integrations.imitation.ImitationTrainer, a "
            "drop-in for bc.BC, or with learn_from_demos"
        )

    # ------------------------------------------------------------------ inference
    def _predict(
        self, observation: torch.Tensor | dict[str, torch.Tensor], deterministic: bool = False
    ) -> torch.Tensor:
        """Raw observations (B, obs_dim) -> raw actions (B, act_dim), or (B,) int64 actions for
        a Discrete action space (:meth:`actions_from_output`)."""
        assert isinstance(observation, torch.Tensor)  # a Box space (checked when built)
        output = self._act(self.obs_normalizer(observation))
        self.check_action_output(output, len(observation))
        return self.actions_from_output(output, deterministic)

    def plain_attributes(self) -> dict[str, Any]:
        """The public attributes the method set on the policy beyond the base class's own that
        are not parameters, buffers or modules (say, in ``_prepare``); ``learn_many`` trains runs
        at once only where these agree."""
        return {
            name: value
            for name, value in vars(self).items()
            if not name.startswith("_") and name not in INSTANCE_ATTRIBUTES
        }

    def check_action_output(self, output: Any, n_rows: int) -> None:
        """:class:`~sb3_decil.errors.MethodOutputError` unless ``output`` (what ``_act``
        returned for ``n_rows`` observations) is a tensor of shape (n_rows, act_dim)."""
        shape = tuple(output.shape) if isinstance(output, torch.Tensor) else None
        if shape != (n_rows, self.act_dim):
            raise MethodOutputError(
                f"{type(self).__name__}._act must return a tensor of shape (B, act_dim) = "
                f"({n_rows}, {self.act_dim}) for {n_rows} observations, got "
                f"{shape if shape is not None else type(output).__name__}"
            )

    def actions_from_output(self, output: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """The networks' action output (B, act_dim) -> raw actions: for a Box action space the
        output unnormalized (B, act_dim); for a Discrete one, output is logits (B, n) and the
        action (B,) int64 (with the space's ``start`` added) is their argmax when
        ``deterministic``, else a sample from their softmax. Samples come from the policy's
        own torch generator (one per device), seeded with the ``seed`` setting when the
        policy is built or loaded (fresh entropy when it is None) and reseeded by
        :meth:`set_sampling_seed`; torch's global generator is never used."""
        if not self.discrete_actions:
            return self.action_normalizer.unnormalize(output)
        if not bool(torch.isfinite(output).all()):
            raise ValueError(
                f"{type(self).__name__} computed non-finite logits (NaN or inf) for this "
                "observation: its weights overflow float32 here (a diverged or altered policy?)"
            )
        if deterministic:
            index = output.argmax(dim=-1)
        else:
            probabilities = torch.softmax(output.float(), dim=-1)
            generator = self._sampling_generator(output.device)
            index = torch.multinomial(probabilities, 1, generator=generator)[:, 0]
        return index + self._action_start

    def _sampling_generator(self, device: torch.device) -> torch.Generator:
        if device not in self._sampling_generators:
            generator = torch.Generator(device=device)
            if self._sampling_seed is None:
                generator.seed()
            else:
                generator.manual_seed(self._sampling_seed)
            self._sampling_generators[device] = generator
        return self._sampling_generators[device]

    def set_sampling_seed(self, seed: int | None) -> None:
        """Reseed the generator behind ``predict(deterministic=False)``'s sampled Discrete
        actions (an int in [0, 2**63 - 1]; None: fresh entropy). Box policies ignore it (their
        ``predict`` does not sample, except DiffusionPolicy, whose noise is torch's global
        generator's)."""
        if seed is not None and not (is_int(seed) and 0 <= seed <= 2**63 - 1):
            raise HyperparameterError(
                f"seed must be None or an int in [0, 2**63 - 1], got {short_repr(seed)}"
            )
        self._sampling_seed = None if seed is None else int(seed)
        self._sampling_generators.clear()

    def _check_observation(self, observation: Any) -> tuple[np.ndarray, bool]:
        """Return (float32 batch (B, obs_dim), was_batched) or raise ValueError.

        A float32 ndarray comes back as a view (no copy); every check runs on every call.
        """
        array = (
            observation if type(observation) is np.ndarray else np.asarray(to_numpy(observation))
        )
        if array.dtype.kind not in "fiu":  # floats and (unsigned) ints; not bool/object/complex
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
        if array.dtype == np.float32:
            batch = array.reshape(-1, self.obs_dim)
        else:
            with np.errstate(over="ignore"):  # beyond float32's range becomes inf: caught below
                batch = array.reshape(-1, self.obs_dim).astype(np.float32)
        if not np.isfinite(batch).all():
            raise ValueError(
                "observation contains NaN or inf, or values beyond float32's range (|x| > 3.4e38)"
            )
        return batch, batched

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Actions for one observation (obs_dim,) or a batch (n_envs, obs_dim), as in SB3.

        Box actions are float32 (act_dim,) or (n_envs, act_dim), clipped to the action space's
        bounds; Discrete actions are int64 of shape () or (n_envs,), the argmax of the logits
        with ``deterministic=True`` and a sample otherwise (:meth:`actions_from_output`). A
        recurrent policy (e.g. ``DeCIL(inference="filter")``) returns its new ``state``, to
        pass back on the next call with ``episode_start`` (n_envs,) marking the envs whose
        episode just began; the others pass ``state`` through unchanged. An untrained policy
        predicts with identity normalizers and its initial weights (a warning says so once).
        Actions and state are always finite: where the networks' output is not (weights that
        overflow float32 for this observation), ValueError.
        """
        if not self.is_fitted:
            self._warn_untrained()
        batch, batched = self._check_observation(observation)
        if self.training:  # train(False) walks every submodule: only when a mode switch is due
            self.set_training_mode(False)
        device = self.device
        with torch.inference_mode():
            tensor = tensor_of(batch, device)
            given_state = state
            output, state = self._predict_with_state(tensor, state, episode_start, deterministic)
            if state is not given_state and state is not None:  # a recurrent policy's own
                self._check_finite_output(state, "state")
            actions: np.ndarray = (output if device.type == "cpu" else output.cpu()).numpy()
            if self.discrete_actions:
                actions = actions.astype(np.int64, copy=False).reshape(-1)
                return (actions if batched else actions.reshape(())), state
            actions = actions.reshape(-1, self.act_dim)
        self._check_finite_output((actions,), "actions")
        # np.clip's result, without its dispatch overhead (same dtype promotion and NaN handling)
        box = cast(spaces.Box, self.action_space)  # not Discrete (returned above)
        actions = np.minimum(np.maximum(actions, box.low), box.high)
        return (actions if batched else actions[0]), state

    def _check_finite_output(self, arrays: tuple[np.ndarray, ...], what: str) -> None:
        """ValueError unless every array of ``predict``'s ``what`` is finite."""
        if not all_finite(arrays):
            raise ValueError(
                f"{type(self).__name__} computed non-finite {what} (NaN or inf) for this "
                "observation: its weights or normalizers overflow float32 here (a diverged or "
                "altered policy?)"
            )

    def forward(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """SB3's ``forward``: raw observations (B, obs_dim), a float tensor on the policy's
        device -> actions as a tensor: (B, act_dim) raw actions, not clipped to the bounds
        (``predict`` clips), or (B,) int64 for a Discrete action space (argmax with
        ``deterministic``, else sampled as in ``predict``). ``policy(obs)`` calls it. It keeps
        no state: a DeCIL filter mode acts as its one-step policy here (the filter's estimate
        travels in ``predict``'s ``state``). Autograd is not disabled (train mode is the
        caller's). ValueError for another shape."""
        if not isinstance(obs, torch.Tensor) or obs.dim() != 2 or obs.shape[1] != self.obs_dim:
            shape = tuple(obs.shape) if isinstance(obs, torch.Tensor) else type(obs).__name__
            raise ValueError(
                f"forward takes a tensor of shape (B, {self.obs_dim}), got {shape}; for one "
                "observation or NumPy arrays use predict"
            )
        if not self.is_fitted:
            self._warn_untrained()
        return self._predict(obs.to(torch.float32), deterministic)

    def _warn_untrained(self) -> None:
        """Warn, once per policy, that it acts before any training."""
        if not self._warned_untrained:
            self._warned_untrained = True
            warnings.warn(
                f"{type(self).__name__} is not trained yet: it acts with identity normalizers "
                "and its initial weights (call learn_from_demos, or load a checkpoint, first)",
                UserWarning,
                stacklevel=3,
            )

    def _predict_with_state(
        self,
        observation: torch.Tensor,
        state: tuple[np.ndarray, ...] | None,
        episode_start: np.ndarray | None,
        deterministic: bool,
    ) -> tuple[torch.Tensor, tuple[np.ndarray, ...] | None]:
        """Raw observations (B, obs_dim) -> (raw actions (B, act_dim), new state); recurrent
        methods override it, the others ignore ``state`` and pass it through."""
        return self._predict(observation, deterministic), state

    def _recurrent_inputs(
        self,
        state: Any,
        episode_start: Any,
        n: int,
        layout: tuple[StateArray, ...],
    ) -> tuple[tuple[torch.Tensor, ...] | None, torch.Tensor | None]:
        """Validate a recurrent ``state`` (the tuple ``predict`` returned, or None; its arrays
        as ``layout`` describes them after their (n,) rows) and ``episode_start`` ((n,) bools,
        None: no episode starts) -> (the state's arrays as tensors or None, (n,) bool tensor,
        or None when no env starts)."""
        device = self.device
        flags = episode_starts(episode_start, n)
        starts = torch.as_tensor(flags, device=device) if flags.any() else None
        if state is None:
            return None, starts
        arrays = state_arrays(state, layout, n, type(self).__name__)
        return tuple(tensor_of(array, device) for array in arrays), starts

    # ------------------------------------------------------------------ export
    def export_onnx(self, path: str | os.PathLike) -> None:
        """Write the policy's ``predict(deterministic=True)`` as an ONNX graph to ``path``: raw
        observations in, actions clipped to the bounds out (Discrete: argmax actions and the
        logits), normalizers and any recurrent state inside; run it without torch with
        :class:`sb3_decil.deploy.OnnxPolicy`. Needs the ``[export]`` extra (onnx); one atomic
        write. :class:`~sb3_decil.errors.ExportError` when the policy does not trace."""
        export.export_onnx(self, path)

    def _export_layout(self) -> GraphLayout:
        """The recurrent state and noise input of the exported graph (default: neither)."""
        return GraphLayout()

    def _export_step(
        self,
        observation: torch.Tensor,
        state: tuple[torch.Tensor, ...],
        episode_start: torch.Tensor | None,
        noise: torch.Tensor | None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """The exported graph's computation (traced, so no Python branch on values): raw
        observations (B, obs_dim), the state arrays of :meth:`_export_layout` ((B, ...) each,
        as ``predict``'s state holds them), ``episode_start`` (B,) bool (None without state)
        and ``noise`` (B, k) or None -> (the action output as :meth:`_act` returns it, the new
        state arrays)."""
        return self._act(self.obs_normalizer(observation)), state

    # ------------------------------------------------------------------ persistence
    def _get_constructor_parameters(self) -> dict[str, Any]:
        """The hyperparameters as JSON-able keyword arguments (SB3's hook, used by ``save``)."""
        return self.hyperparameters.to_dict()

    def entries_allowed_infinite(self) -> frozenset[str]:
        """State-dict entries that may hold +-inf (bounds or thresholds not set before
        training); checkpoints refuse inf in any other entry and NaN in every entry."""
        return frozenset()

    def loaded_state_problem(self) -> str | None:
        """Why the tensors just loaded from a checkpoint are not a state this policy can act
        from (e.g. DiffusionPolicy's clamp range inverted), or None; ``load`` refuses the
        file then. Finiteness and the normalizers are checked already."""
        return None

    def save(self, path: str | os.PathLike) -> None:
        """Write one atomic safetensors file (weights, normalizers, hyperparameters, spaces and
        ``env_id`` when set). :class:`~sb3_decil.errors.SaveError`, with the previous file kept,
        when a weight is NaN or inf or ``env_id`` is no registered id (what :meth:`load`
        refuses), or when ``path`` is named ``.onnx`` or holds an ONNX export."""
        path = as_path(path)
        head = read_head(path)
        if path.suffix.lower() == ".onnx" or (
            checkpoint.looks_like_onnx(head) and not starts_like_safetensors(head)
        ):
            raise SaveError(
                f"cannot save to {path}: it is named or holds an ONNX export, which a checkpoint "
                "never replaces (name the checkpoint .safetensors); nothing was written"
            )
        settings = self._get_constructor_parameters()
        header = {
            "class": self.registry_name,
            "kwargs": settings,
            "observation_space": space_to_json(self.observation_space),
            "action_space": space_to_json(self.action_space),
        }
        if self.env_id is not None:
            if (problem := env_id_problem(self.env_id)) is not None:
                raise SaveError(f"cannot save to {path}: env_id: {problem}; nothing was written")
            header["env_id"] = self.env_id
        tensors = dict(self.state_dict())
        self._check_saved_layout(path, tensors, settings)
        checkpoint.write_checkpoint(path, tensors, header, self.entries_allowed_infinite())

    def _check_saved_layout(
        self, path: Path, tensors: dict[str, torch.Tensor], settings: dict[str, Any]
    ) -> None:
        """SaveError, before anything is written, unless ``tensors`` have the names, shapes and
        dtypes of a fresh build with these settings (what :meth:`load` requires): e.g. after
        ``policy.double()``."""
        expected = _tensor_layout(type(self), self.observation_space, self.action_space, settings)
        for name in sorted(set(expected) | set(tensors)):
            tensor = tensors.get(name)
            found = None if tensor is None else (tuple(tensor.shape), _dtype_name(tensor.dtype))
            if found != expected.get(name):
                built = expected.get(name)
                raise SaveError(
                    f"cannot save to {path}: {name!r} is {_describe_layout(found)}, where a "
                    f"fresh {type(self).__name__} with these settings holds "
                    f"{_describe_layout(built)} (a checkpoint holds what load builds: after "
                    "policy.double() or .half(), call policy.float() first); nothing was written"
                )

    @classmethod
    def load(
        cls: type[PolicyT],
        path: str | os.PathLike,
        device: torch.device | str = "auto",
        env: Any | None = None,
    ) -> PolicyT:
        """Load a policy saved with :meth:`save`; no pickle is executed.

        The hyperparameters in the file are validated before any network is built. With
        ``env`` (a Gymnasium env or SB3 VecEnv), its spaces must match the policy's. Raises
        :class:`~sb3_decil.errors.CheckpointError` for files that are not ours, corrupt or of
        another format version or class.
        """
        if env is not None and not all(
            hasattr(env, name) for name in ("observation_space", "action_space")
        ):
            raise TypeError(
                "env must be a Gymnasium env or an SB3 VecEnv (to check its spaces), got "
                f"{type(env).__name__}"
                + (f": pass gym.make({env!r})" if isinstance(env, str) else "")
            )
        device = resolve_device(device)
        with checkpoint.CheckpointFile(path) as file:
            policy = _policy_from_file(cls, file, device)
        if env is not None:
            warn_if_vec_normalize(env)
            check_spaces_match(
                policy.observation_space,
                policy.action_space,
                env.observation_space,
                env.action_space,
            )
        return policy


def _checkpoint_class(cls: type, class_name: Any, path: Path) -> type[ImitationPolicy]:
    """The registered class a checkpoint names. One saved from a script's class
    (``__main__.Name``) is ``cls`` when ``cls`` is that class by name (``Name.load(path)``,
    the class since imported from a module). CheckpointError otherwise, saying what to import."""
    if not isinstance(class_name, str):
        raise CheckpointError(f"{path} holds an unknown policy class {short_repr(class_name)}")
    try:
        return policy_class(class_name)
    except KeyError:
        pass
    module, _, qualname = class_name.rpartition(".")
    if module == "__main__" and cls.__qualname__ == qualname and not inspect.isabstract(cls):
        return cast(type[ImitationPolicy], cls)
    if module == "__main__":
        name = qualname if qualname.isidentifier() and len(qualname) <= 100 else "TheClass"
        fix = (
            f"load it with {name}.load(path), that class defined or imported (define policy "
            "classes in a module to load their files by load_policy)"
        )
    elif module:
        fix = f"import {short_repr(module)} first, which defines it"
    else:
        fix = f"no policy class is registered under that name ({builtin_policy_names()} ship)"
    raise CheckpointError(f"{path} holds an unknown policy class {short_repr(class_name)}: {fix}")


def _policy_from_file(
    cls: type[PolicyT], file: checkpoint.CheckpointFile, device: torch.device
) -> PolicyT:
    """The policy an opened checkpoint describes: its class, settings, spaces and tensor
    layout checked before any network is built, its tensors then read into the new
    policy's own (no second copy in memory). CheckpointError for anything that does not fit."""
    path, header, layout = file.path, file.header, file.layout
    policy_cls = _checkpoint_class(cls, header.get("class"), path)
    if not issubclass(policy_cls, cls):
        raise CheckpointError(
            f"{path} holds a {policy_cls.__name__} policy, not a {cls.__name__}; use "
            "sb3_decil.load_policy to load any policy"
        )

    def invalid(what: str, error: Exception) -> CheckpointError:
        return CheckpointError(
            f"{path} does not describe a valid {policy_cls.__name__} ({what}): "
            f"{short_repr(str(error), 300)}"
        )

    env_id = header.get("env_id")
    if env_id is not None and env_id_problem(env_id) is not None:
        # gymnasium.make("module:Id") imports the module: an id read from a file never may
        raise invalid(
            "env id", ValueError(f"not a registered env id (no ':'): {short_repr(env_id)}")
        )
    kwargs = header.get("kwargs")
    if not isinstance(kwargs, dict):
        raise invalid("hyperparameters", TypeError("no hyperparameter object (kwargs)"))
    try:
        hyperparameters = policy_cls.Hyperparameters.from_dict(kwargs)
    except HyperparameterError as error:
        raise invalid("hyperparameters", error) from error
    try:
        observation_space = space_from_json(header.get("observation_space"))
        action_space = space_from_json(header.get("action_space"))
    except CheckpointError as error:
        raise invalid("spaces", error) from error
    settings = hyperparameters.to_dict()
    try:
        expected = _tensor_layout(policy_cls, observation_space, action_space, settings)
    except (SpaceMismatchError, HyperparameterError) as error:
        raise invalid("contents", error) from error
    if expected != layout:
        differing = sorted(set(expected) ^ set(layout)) or sorted(
            name for name in expected if expected[name] != layout[name]
        )
        raise invalid(
            "contents",
            ValueError(f"tensors differ from what the hyperparameters imply: {differing[:5]}"),
        )
    # the settings, spaces and tensor layout are checked (the layout tiles the file, so the
    # policy needs no more memory than the file's size): what fails from here on is a bug
    policy = policy_cls(observation_space, action_space, device=device, **settings)
    state = policy.state_dict()  # the policy's own tensors, filled from the file in place
    file.read_into(state, policy.entries_allowed_infinite())
    policy.load_state_dict(state, strict=True)  # runs the load hooks (normalizers' flags)
    for normalizer in (policy.obs_normalizer, policy.action_normalizer):
        if bool(normalizer.fitted) and not bool((normalizer.scale > 0).all()):
            raise invalid("contents", ValueError("a normalizer scale is <= 0"))
    problem = policy.loaded_state_problem()
    if problem is not None:
        raise invalid("contents", ValueError(problem))
    policy.env_id = env_id
    return policy


def _dtype_name(dtype: torch.dtype) -> str:
    return SAFETENSORS_DTYPES.get(dtype, str(dtype))


def _describe_layout(entry: tuple[tuple[int, ...], str] | None) -> str:
    """ "a F64 tensor of shape (4,)", or "missing"."""
    return "missing" if entry is None else f"a {entry[1]} tensor of shape {entry[0]}"


def _tensor_layout(
    policy_cls: type[ImitationPolicy],
    observation_space: spaces.Space,
    action_space: spaces.Space,
    settings: dict[str, Any],
) -> checkpoint.TensorLayout:
    """Names, shapes and dtypes of the state dict of ``policy_cls`` with these settings, from a
    skeleton on the meta device (no memory, however large the settings). Every policy class
    must build there; settings that do not fit the spaces raise their named error."""
    with torch.device("meta"):
        skeleton = policy_cls(observation_space, action_space, device="meta", **settings)
    return {
        name: (tuple(tensor.shape), _dtype_name(tensor.dtype))
        for name, tensor in skeleton.state_dict().items()
    }


def _signature(cls: type[ImitationPolicy]) -> inspect.Signature:
    """``(observation_space, action_space, *, <hyperparameters>, device="auto",
    optimizer_kwargs=None)`` for help()."""
    keyword = inspect.Parameter.KEYWORD_ONLY
    parameters = [
        inspect.Parameter("observation_space", inspect.Parameter.POSITIONAL_OR_KEYWORD),
        inspect.Parameter("action_space", inspect.Parameter.POSITIONAL_OR_KEYWORD),
        *(
            inspect.Parameter(field.name, keyword, default=field.default)
            for field in dataclasses.fields(cls.Hyperparameters)
        ),
        inspect.Parameter("device", keyword, default="auto"),
        inspect.Parameter("optimizer_kwargs", keyword, default=None),
    ]
    return inspect.Signature(parameters)


def load_policy(
    path: str | os.PathLike, device: torch.device | str = "auto", env: Any | None = None
) -> ImitationPolicy:
    """Load any sb3_decil policy; its class is read from the file."""
    return ImitationPolicy.load(path, device=device, env=env)
