"""Run an exported policy without torch: :class:`OnnxPolicy` loads a file written by
``policy.export_onnx(path)`` and predicts with onnxruntime, as the policy's own ``predict`` does.

Needs numpy, gymnasium and onnxruntime only (the ``[export]`` extra): it runs where torch and
Stable-Baselines3 are not installed. Where they are, ``import sb3_decil.deploy`` imports them
too (through the ``sb3_decil`` package).

The graph of an export (format :data:`FORMAT_VERSION`), every axis 0 of size ``batch``:

- inputs: ``observation`` (batch, obs_dim) float32 in raw units; for a recurrent policy
  ``episode_start`` (batch,) bool and one ``state.<name>`` per state array (batch, ...) float32;
  for DiffusionPolicy ``noise`` (batch, sample_dim) float32, the DDIM start;
- outputs: ``actions``, (batch, act_dim) float32 clipped to the action space's bounds, or
  (batch,) int64 argmax actions for a Discrete space, followed by ``logits`` (batch, n); then one
  ``next_state.<name>`` per state array. An env whose ``episode_start`` is true restarts its
  state inside the graph.

What the graph needs besides it is in the model's ``metadata_props``, each under the
:data:`METADATA_PREFIX`: ``format``, ``version`` (sb3_decil's), ``class``, ``inference`` (a DeCIL
inference mode, or ``""``), ``hyperparameters``, ``observation_space`` and ``action_space`` (JSON
of :func:`sb3_decil.spaces.space_to_json`), ``state`` (JSON list of ``{"name", "shape"}``, the
shape after the batch axis), ``noise`` (JSON list of the deterministic DDIM start, or ``null``)
and, when known, ``env_id``.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_decil.errors import (
    CheckpointError,
    OnnxModelError,
    is_int,
    missing_extra,
    short_repr,
)
from sb3_decil.files import (
    UnreadableFileError,
    as_path,
    open_regular_file,
    starts_like_safetensors,
)
from sb3_decil.spaces import space_from_json

FORMAT_VERSION = 1
"""Version of the graph and metadata layout that :class:`OnnxPolicy` reads."""
METADATA_PREFIX = "sb3_decil."
"""The prefix of every ``metadata_props`` key an export writes and :class:`OnnxPolicy` reads."""
OBSERVATION, EPISODE_START, NOISE = "observation", "episode_start", "noise"
ACTIONS, LOGITS = "actions", "logits"
STATE_INPUT, STATE_OUTPUT = "state.", "next_state."
MAX_STATE_ARRAYS = 64
MAX_STATE_SIZE = 1_000_000
"""Largest number of state arrays, and of elements per env in one, that metadata may declare."""
_STATE_NAME = re.compile(r"[a-z][a-z0-9_]{0,63}")
MAX_MODEL_BYTES = 2**31
"""Largest file :class:`OnnxPolicy` reads (protobuf's limit on one ONNX model without external
data, which exports never use)."""


@dataclass(frozen=True)
class StateArray:
    """One array of a recurrent policy's ``state``: ``(n_envs, *shape)`` float32;
    ``nonnegative``: its values are variances or counts, and a negative one is refused."""

    name: str
    shape: tuple[int, ...]
    nonnegative: bool = False


@dataclass(frozen=True)
class GraphLayout:
    """What an exported graph carries besides observations and actions.

    Attributes:
        state: the arrays of ``predict``'s ``state``, in order (empty: not recurrent).
        noise: the deterministic initial noise (sample_dim floats) of a policy whose graph takes
            a ``noise`` input (DiffusionPolicy), or None.
    """

    state: tuple[StateArray, ...] = ()
    noise: tuple[float, ...] | None = None

    def input_names(self) -> list[str]:
        """The graph's input names, in order."""
        names = [OBSERVATION]
        if self.state:
            names += [EPISODE_START, *(STATE_INPUT + array.name for array in self.state)]
        return names + ([NOISE] if self.noise is not None else [])

    def output_names(self, discrete: bool) -> list[str]:
        """The graph's output names, in order."""
        return [ACTIONS, *([LOGITS] if discrete else [])] + [
            STATE_OUTPUT + array.name for array in self.state
        ]


@dataclass(frozen=True)
class ModelInfo:
    """The metadata of an export (module docstring)."""

    policy_class: str
    inference: str
    version: str
    hyperparameters: dict[str, Any]
    observation_space: spaces.Box
    action_space: spaces.Box | spaces.Discrete
    layout: GraphLayout
    env_id: str | None = None

    def to_metadata(self) -> dict[str, str]:
        """The entries of the model's ``metadata_props``."""
        from sb3_decil.spaces import space_to_json

        entries = {
            "format": str(FORMAT_VERSION),
            "version": self.version,
            "class": self.policy_class,
            "inference": self.inference,
            "hyperparameters": json.dumps(self.hyperparameters, sort_keys=True),
            "observation_space": json.dumps(space_to_json(self.observation_space)),
            "action_space": json.dumps(space_to_json(self.action_space)),
            "state": json.dumps([_state_to_json(a) for a in self.layout.state]),
            "noise": json.dumps(None if self.layout.noise is None else list(self.layout.noise)),
        }
        if self.env_id is not None:
            entries["env_id"] = self.env_id
        return {METADATA_PREFIX + key: value for key, value in entries.items()}

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, str], source: str) -> ModelInfo:
        """Validate the ``metadata_props`` of the model read from ``source`` (named in errors);
        :class:`~sb3_decil.errors.OnnxModelError` for anything missing, of another format or
        malformed."""
        ours = {
            key[len(METADATA_PREFIX) :]: value
            for key, value in metadata.items()
            if key.startswith(METADATA_PREFIX)
        }
        if "format" not in ours:
            raise OnnxModelError(
                f"{source} is an ONNX model but not one exported by sb3_decil (no "
                f"{METADATA_PREFIX}format metadata): export it with policy.export_onnx(path)"
            )
        if ours["format"] != str(FORMAT_VERSION):
            raise OnnxModelError(
                f"{source} has export format {short_repr(ours['format'])}; this sb3_decil reads "
                f"format {FORMAT_VERSION}: export the policy again with this version"
            )

        def entry(key: str, parse: bool = True) -> Any:
            if key not in ours:
                raise OnnxModelError(f"{source} lacks the {METADATA_PREFIX}{key} metadata")
            if not parse:
                return ours[key]
            try:
                return json.loads(ours[key])
            except ValueError as error:
                raise OnnxModelError(
                    f"{source}'s {METADATA_PREFIX}{key} metadata is not JSON: {error}"
                ) from None

        try:
            observation_space = space_from_json(entry("observation_space"))
            action_space = space_from_json(entry("action_space"))
        except CheckpointError as error:
            raise OnnxModelError(f"{source} describes an invalid space: {error}") from None
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise OnnxModelError(f"{source}'s observation space is not a 1-D Box")
        if isinstance(action_space, spaces.Box) and len(action_space.shape) != 1:
            raise OnnxModelError(f"{source}'s action space is not a 1-D Box or Discrete")
        hyperparameters = entry("hyperparameters")
        if not isinstance(hyperparameters, dict):
            raise OnnxModelError(f"{source}'s hyperparameters metadata is not a JSON object")
        env_id = ours.get("env_id")
        inference = entry("inference", parse=False)
        layout = GraphLayout(_state_from_json(entry("state"), source), _noise(entry, source))
        if inference and (inference == "one_step") != (not layout.state):
            raise OnnxModelError(
                f"{source}'s inference metadata {short_repr(inference)} does not match its "
                f"state layout ({len(layout.state)} arrays): a one-step graph has none, a filter "
                "mode's has its memory"
            )
        return cls(
            policy_class=entry("class", parse=False),
            inference=inference,
            version=entry("version", parse=False),
            hyperparameters=hyperparameters,
            observation_space=observation_space,
            action_space=action_space,
            layout=layout,
            env_id=env_id,
        )


def _state_to_json(array: StateArray) -> dict[str, Any]:
    """``{"name", "shape"}``, and ``"nonnegative": true`` where it is set."""
    entry: dict[str, Any] = {"name": array.name, "shape": list(array.shape)}
    if array.nonnegative:
        entry["nonnegative"] = True
    return entry


def _state_from_json(description: Any, source: str) -> tuple[StateArray, ...]:
    valid = isinstance(description, list) and len(description) <= MAX_STATE_ARRAYS
    arrays = []
    for item in description if valid else ():
        item = item if isinstance(item, dict) else {}
        name, shape, nonnegative = item.get("name"), item.get("shape"), item.get("nonnegative")
        if not (
            isinstance(name, str)
            and _STATE_NAME.fullmatch(name)
            and isinstance(shape, list)
            and len(shape) <= 8
            and all(type(n) is int and n >= 0 for n in shape)
            and math.prod(shape) <= MAX_STATE_SIZE
            and nonnegative in (None, True, False)
        ):
            valid = False
            break
        arrays.append(StateArray(name, tuple(shape), bool(nonnegative)))
    if not valid or len({a.name for a in arrays}) != len(arrays):
        raise OnnxModelError(
            f"{source}'s state metadata must be a list of distinct {{name, shape[, nonnegative]}} "
            f"entries, got {short_repr(description)}"
        )
    return tuple(arrays)


def _noise(entry: Any, source: str) -> tuple[float, ...] | None:
    noise = entry("noise")
    if noise is None:
        return None
    if (
        not isinstance(noise, list)
        or not 0 < len(noise) <= MAX_STATE_SIZE
        or not all(type(v) in (int, float) and math.isfinite(v) for v in noise)
    ):
        raise OnnxModelError(f"{source}'s noise metadata must be a list of finite numbers")
    return tuple(float(v) for v in noise)


def _onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError as error:
        raise ImportError(missing_extra("onnxruntime", "export", "onnxruntime==1.30.0")) from error
    return onnxruntime


class OnnxPolicy:
    """A policy exported by ``policy.export_onnx(path)``, run with onnxruntime; no torch needed.

    ``predict`` is SB3's and the policy's own, so SB3's ``evaluate_policy`` and sb3_decil's
    evaluation take an ``OnnxPolicy`` as they take the policy. ``threads``: onnxruntime's
    intra-op threads (default 1, the fastest for one observation); ``seed``: the generator of
    ``deterministic=False`` samples (Discrete actions, DiffusionPolicy's initial noise; None:
    fresh entropy); ``providers``: onnxruntime's execution providers in order of preference,
    those not available here skipped (ValueError when none is, or for an unknown name).
    :class:`~sb3_decil.errors.OnnxModelError` for a path that is not such an export (a missing
    file, a folder, a FIFO or device, which are refused before they are opened, a policy
    checkpoint, a file of another kind).

    Attributes:
        observation_space, action_space: the policy's spaces, as it was exported.
        info: the export's metadata (:class:`ModelInfo`): class, inference mode, sb3_decil
            version, hyperparameters, state layout.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        threads: int = 1,
        seed: int | None = None,
        providers: Sequence[str] = ("CPUExecutionProvider",),
    ) -> None:
        onnxruntime = _onnxruntime()
        path = as_path(path)
        usable = _check_session_arguments(
            threads,
            seed,
            providers,
            onnxruntime.get_all_providers(),
            onnxruntime.get_available_providers(),
        )
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
        options.log_severity_level = 3  # errors only: onnxruntime's warnings go to stderr
        model = _read_model(path)
        try:
            session = onnxruntime.InferenceSession(model, options, providers=usable)
        except Exception as error:  # onnxruntime's own exception types derive from Exception
            raise OnnxModelError(
                f"{path} is not a valid ONNX model: {short_repr(str(error), 300)}"
            ) from None
        self.info = ModelInfo.from_metadata(session.get_modelmeta().custom_metadata_map, str(path))
        self.observation_space = self.info.observation_space
        self.action_space = self.info.action_space
        self._session = session
        self._layout = self.info.layout
        self._discrete = isinstance(self.action_space, spaces.Discrete)
        self._obs_dim = int(self.observation_space.shape[0])
        self._outputs = self._layout.output_names(self._discrete)
        self._check_graph(str(path))
        self._rng = np.random.default_rng(None if seed is None else int(seed))
        if not self._discrete:
            self._action_dtype = np.result_type(np.float32, self.action_space.dtype)

    @property
    def env_id(self) -> str | None:
        """The Gymnasium id of the env the policy was for, when its export recorded one."""
        return self.info.env_id

    @property
    def is_recurrent(self) -> bool:
        """Whether ``predict`` takes and returns a ``state`` (DeCIL's filter modes,
        RecurrentBC)."""
        return bool(self._layout.state)

    def _check_graph(self, source: str) -> None:
        """OnnxModelError unless the graph's inputs and outputs are what the metadata implies."""
        act = 1 if self._discrete else int((self.action_space.shape or (1,))[0])
        noise = () if self._layout.noise is None else (len(self._layout.noise),)
        expected_inputs: dict[str, tuple[int | None, ...]] = {
            OBSERVATION: (self._obs_dim,),
            EPISODE_START: (),
            NOISE: noise,
        }
        expected_outputs: dict[str, tuple[int | None, ...]] = {
            ACTIONS: () if self._discrete else (act,),
            LOGITS: (None,),
        }
        for array in self._layout.state:
            expected_inputs[STATE_INPUT + array.name] = array.shape
            expected_outputs[STATE_OUTPUT + array.name] = array.shape
        for kind, nodes, names, shapes in (
            ("inputs", self._session.get_inputs(), self._layout.input_names(), expected_inputs),
            ("outputs", self._session.get_outputs(), self._outputs, expected_outputs),
        ):
            found = [node.name for node in nodes]
            if found != names:
                raise OnnxModelError(
                    f"{source}'s graph has {kind} {short_repr(found)}, but its metadata implies "
                    f"{names}"
                )
            for node in nodes:
                trailing = tuple(node.shape[1:])
                expected = shapes[node.name]
                if len(trailing) != len(expected) or any(
                    e is not None and t != e for t, e in zip(trailing, expected, strict=True)
                ):
                    raise OnnxModelError(
                        f"{source}'s graph {kind[:-1]} {node.name} has shape {node.shape}, but "
                        f"its metadata implies (batch, {', '.join(map(str, expected))})"
                    )

    def _check_observation(self, observation: Any) -> tuple[np.ndarray, bool]:
        """(float32 batch (n, obs_dim), was_batched), or ValueError as the policy's predict."""
        array = observation if type(observation) is np.ndarray else np.asarray(observation)
        if array.dtype.kind not in "fiu":
            raise ValueError(f"observation must be a real-valued array, got dtype {array.dtype}")
        if array.shape == (self._obs_dim,):
            batched = False
        elif array.ndim == 2 and array.shape[1] == self._obs_dim:
            batched = True
        else:
            raise ValueError(
                f"observation must have shape ({self._obs_dim},) or (n_envs, {self._obs_dim}), "
                f"got {array.shape}"
            )
        with np.errstate(over="ignore"):  # beyond float32's range becomes inf: caught below
            batch = array.reshape(-1, self._obs_dim).astype(np.float32, copy=False)
        if not np.isfinite(batch).all():
            raise ValueError(
                "observation contains NaN or inf, or values beyond float32's range (|x| > 3.4e38)"
            )
        return batch, batched

    def _state_feeds(self, state: Any, episode_start: Any, n: int) -> dict[str, np.ndarray]:
        """The graph's ``episode_start`` and state inputs for ``n`` envs; state None starts every
        env. ValueError for a state or episode_start of the wrong kind or shape."""
        arrays = self._layout.state
        if state is None:
            starts = np.ones(n, dtype=bool)
            values = [np.zeros((n, *a.shape), np.float32) for a in arrays]
        else:
            starts = episode_starts(episode_start, n)
            values = state_arrays(state, arrays, n, "OnnxPolicy")
        feeds: dict[str, np.ndarray] = {EPISODE_START: starts}
        feeds.update(zip((STATE_INPUT + a.name for a in arrays), values, strict=True))
        return feeds

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Actions for one observation (obs_dim,) or a batch (n_envs, obs_dim), as the exported
        policy's ``predict``: Box actions float32 (act_dim,) or (n_envs, act_dim) within the
        bounds; Discrete actions int64 () or (n_envs,), the argmax (``deterministic``) or a
        sample of the logits' softmax. A recurrent policy returns its new ``state`` to pass back
        with ``episode_start`` (n_envs,) bools; a stateless one returns ``state`` unchanged."""
        batch, batched = self._check_observation(observation)
        n = len(batch)
        feeds = {OBSERVATION: batch}
        if self._layout.state:
            feeds.update(self._state_feeds(state, episode_start, n))
        if self._layout.noise is not None:
            noise_dim = len(self._layout.noise)
            feeds[NOISE] = (
                np.broadcast_to(np.asarray(self._layout.noise, np.float32), (n, noise_dim))
                if deterministic
                else self._rng.standard_normal((n, noise_dim), dtype=np.float32)
            )
        outputs = self._session.run(self._outputs, feeds)
        if self._layout.state:
            state = tuple(outputs[2 if self._discrete else 1 :])
        actions = outputs[0]
        if self._discrete:
            if not deterministic:
                actions = self._sample(outputs[1])
            return (actions if batched else actions.reshape(())), state
        actions = actions.astype(self._action_dtype, copy=False)
        return (actions if batched else actions[0]), state

    def _sample(self, logits: np.ndarray) -> np.ndarray:
        """One action per row of ``logits`` (n, n_actions), drawn from their softmax."""
        shifted = np.exp(logits.astype(np.float64) - logits.max(axis=1, keepdims=True))
        cumulative = np.cumsum(shifted / shifted.sum(axis=1, keepdims=True), axis=1)
        draws = self._rng.random((len(logits), 1))
        index = np.minimum((cumulative < draws).sum(axis=1), logits.shape[1] - 1)
        discrete = self.action_space
        assert isinstance(discrete, spaces.Discrete)  # logits come from Discrete actions only
        return index.astype(np.int64) + int(discrete.start)

    def __repr__(self) -> str:
        mode = f", inference={self.info.inference!r}" if self.info.inference else ""
        return f"OnnxPolicy({self.info.policy_class}{mode}, {self.observation_space} -> {self.action_space})"


def _check_session_arguments(
    threads: Any, seed: Any, providers: Any, known: Sequence[str], available: Sequence[str]
) -> list[str]:
    """The ``providers`` available here, in their order (a preference list, as onnxruntime
    takes it); TypeError or ValueError, naming the argument, unless ``threads`` is an int >= 1,
    ``seed`` None or an int >= 0 and ``providers`` a list or tuple of ``known`` provider names
    of which at least one is ``available``."""
    if not is_int(threads) or threads < 1:
        raise ValueError(f"threads must be an int >= 1, got {short_repr(threads)}")
    if seed is not None and (not is_int(seed) or seed < 0):
        raise ValueError(f"seed must be None or an int >= 0, got {short_repr(seed)}")
    if not isinstance(providers, list | tuple) or not all(isinstance(p, str) for p in providers):
        raise TypeError(
            "providers must be a list or tuple of onnxruntime provider names, e.g. "
            f"['CPUExecutionProvider'], got {short_repr(providers)}"
        )
    unknown = [name for name in providers if name not in known]
    if unknown:
        raise ValueError(f"unknown onnxruntime providers {unknown} (known: {list(known)})")
    usable = [name for name in providers if name in available]
    if not usable:
        raise ValueError(
            f"none of the providers {list(providers)} is available here (available: "
            f"{list(available)})"
        )
    return usable


def _read_model(path: Path) -> bytes:
    """The bytes of the model file at ``path``; :class:`OnnxModelError` for anything that is
    not a readable regular file of at most :data:`MAX_MODEL_BYTES` (checked before reading:
    a FIFO would block, a device stream without end), or for a policy checkpoint."""
    try:
        handle = open_regular_file(path)
    except UnreadableFileError as error:
        if error.missing:
            raise OnnxModelError(f"no ONNX model at {path}") from None
        raise OnnxModelError(f"cannot read {path} as an ONNX model: {error.reason}") from None
    with handle:
        size = os.fstat(handle.fileno()).st_size
        if size > MAX_MODEL_BYTES:
            raise OnnxModelError(
                f"{path} is not an sb3_decil export: {size} bytes, more than the "
                f"{MAX_MODEL_BYTES} of an ONNX model"
            )
        model = handle.read(size)
    if starts_like_safetensors(model[:9]):
        raise OnnxModelError(
            f"{path} is a policy checkpoint (what policy.save writes), not an ONNX export: load "
            "it with sb3_decil.load_policy, or write an export with policy.export_onnx(path)"
        )
    return model


def state_arrays(
    state: Any, layout: Sequence[StateArray], n: int, owner: str = "the policy"
) -> list[np.ndarray]:
    """A recurrent ``state`` as float32 arrays of shapes ``(n, *shape)``, one per entry of
    ``layout``; ValueError unless it is the tuple ``predict`` returned (that many finite arrays
    of those shapes, none negative where ``nonnegative``). ``owner`` names the policy in the
    message."""
    shapes = [array.shape for array in layout]
    if not isinstance(state, tuple | list) or len(state) != len(shapes):
        given = (
            f"a {len(state)}-{type(state).__name__}"
            if isinstance(state, tuple | list)
            else type(state).__name__
        )
        raise ValueError(
            f"{owner}'s state must be the {len(shapes)}-tuple returned by predict, got {given} "
            "(the state of another policy or inference mode?)"
        )
    values = []
    for index, (value, shape) in enumerate(zip(state, shapes, strict=True)):
        try:
            value = np.asarray(value, dtype=np.float32)
        except (TypeError, ValueError) as error:
            raise ValueError(f"state must hold arrays of numbers: {error}") from None
        if value.shape != (n, *shape):
            raise ValueError(
                f"state array {index} must have shape {(n, *shape)} (one row per env, for "
                f"{n} observation{'s' if n != 1 else ''}), got shape {value.shape}"
            )
        values.append(value)
    if not all_finite(values):
        raise ValueError("state must hold finite arrays, got NaN or inf")
    for array, value in zip(layout, values, strict=True):
        if array.nonnegative and value.min(initial=0.0) < 0:
            raise ValueError(
                f"state array {array.name} holds variances or counts, which are >= 0; got "
                f"{value.min()} (a state predict did not return?)"
            )
    return values


def all_finite(arrays: Sequence[np.ndarray]) -> bool:
    """Whether every entry of every array is finite (one ``isfinite`` over all of them)."""
    if len(arrays) == 1:
        return bool(np.isfinite(arrays[0]).all())
    return bool(np.isfinite(np.concatenate([array.ravel() for array in arrays])).all())


def episode_starts(episode_start: Any, n: int) -> np.ndarray:
    """``predict``'s ``episode_start`` for ``n`` envs as (n,) bools: None (no starts), a scalar
    or (n,) of bools or 0 / 1; ValueError for anything else (the policies' and wrappers' check
    too)."""
    if episode_start is None:
        return np.zeros(n, dtype=bool)
    starts = np.asarray(episode_start)
    if starts.shape not in ((n,), ()) or starts.dtype == object:
        raise ValueError(f"episode_start must have shape ({n},), got {starts.shape}")
    if starts.dtype != bool and not (
        np.issubdtype(starts.dtype, np.number) and np.isin(starts, (0, 1)).all()
    ):
        raise ValueError(f"episode_start must hold bools (or 0 / 1), got {starts.tolist()}")
    return np.broadcast_to(starts.astype(bool), (n,)).copy()
