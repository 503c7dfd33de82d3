"""Hyperparameters: one frozen dataclass per method, validated once, stored in checkpoints.

A method declares its settings as fields made with :func:`hyperparameter` (default, allowed
range or choices). Construction coerces numpy scalars to Python numbers, checks type,
finiteness and range of every field, and raises :class:`~sb3_decil.errors.HyperparameterError`
naming the field. The same declaration is what ``save`` writes and what ``load`` validates
before building any network.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import numbers
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from sb3_decil.errors import HyperparameterError, short_repr
from sb3_decil.nn import NORMALIZATIONS

HyperparametersT = TypeVar("HyperparametersT", bound="Hyperparameters")

MAX_SEQUENCE_LENGTH = 1_000_000
"""Default bound on a sequence setting's length (a field may declare a tighter one)."""
MAX_TEXT_LENGTH = 100_000
"""Longest string setting (a name, or DART's options as JSON)."""


def hyperparameter(
    default: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    choices: Sequence[Any] | None = None,
    legacy: dict[Any, Any] | None = None,
    max_length: int = MAX_SEQUENCE_LENGTH,
) -> Any:
    """A dataclass field with its validation rule: ``low <= value <= high`` (``low < value``
    when not ``low_inclusive``) for numbers and their sequences, or membership in ``choices``;
    a sequence has at most ``max_length`` elements (checked before any element is).
    ``legacy`` maps values of an older declaration (e.g. ``{True: "next_state"}``) to current
    ones, so checkpoints that store them still load."""
    rule: dict[str, Any] = {
        "low": low,
        "high": high,
        "low_inclusive": low_inclusive,
        "choices": choices,
    }
    rule["legacy"], rule["max_length"] = legacy or {}, max_length
    return dataclasses.field(default=default, metadata={"rule": rule})


NO_RULE: dict[str, Any] = {
    "low": None,
    "high": None,
    "low_inclusive": True,
    "choices": None,
    "legacy": {},
    "max_length": MAX_SEQUENCE_LENGTH,
}
"""The rule of a field declared without :func:`hyperparameter`: only its type is checked."""

SETTING_TYPES = (int, float, bool, str, type(None))
"""What a setting (or a tuple setting's elements) may be, i.e. what checkpoints store as JSON."""


def _allowed_types(annotation: Any) -> tuple[tuple[type, ...], bool]:
    """(element types, is_sequence) of an annotation such as ``int``, ``float | None`` or
    ``tuple[int, ...] | None``; ``type(None)`` is among the element types when None is allowed."""
    options = typing.get_args(annotation) if _is_union(annotation) else (annotation,)
    kinds: list[type] = []
    is_sequence = False
    for option in options:
        if typing.get_origin(option) is tuple:
            is_sequence = True
            kinds.append(typing.get_args(option)[0])
        else:
            kinds.append(option)
    return tuple(kinds), is_sequence


def _is_union(annotation: Any) -> bool:
    return typing.get_origin(annotation) in (typing.Union, types.UnionType)


def _coerce_scalar(name: str, value: Any, kinds: tuple[type, ...]) -> Any:
    """``value`` as the first matching Python type of ``kinds`` (numpy scalars accepted)."""
    if value is None:
        if type(None) in kinds:
            return None
        raise HyperparameterError(f"{name} must not be None")
    if isinstance(value, np.generic):
        value = value.item()
    if bool in kinds and isinstance(value, bool):
        return value
    if int in kinds and isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return int(value)
    if float in kinds and isinstance(value, numbers.Real) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:  # an int beyond float's range
            number = math.inf
        if not math.isfinite(number):
            raise HyperparameterError(f"{name} must be finite, got {short_repr(value)}")
        return number
    if str in kinds and isinstance(value, str):
        if len(value) > MAX_TEXT_LENGTH:
            raise HyperparameterError(
                f"{name} must be at most {MAX_TEXT_LENGTH} characters, got {len(value)}"
            )
        return value
    wanted = " or ".join("None" if k is type(None) else k.__name__ for k in kinds)
    raise HyperparameterError(
        f"{name} must be {wanted}, got {type(value).__name__} {short_repr(value)}"
    )


def _check_rule(name: str, value: Any, rule: dict[str, Any]) -> None:
    if value is None:
        return
    if rule["choices"] is not None and value not in rule["choices"]:
        raise HyperparameterError(
            f"{name} must be one of {tuple(rule['choices'])}, got {short_repr(value)}"
        )
    low, high = rule["low"], rule["high"]
    too_low = low is not None and (value < low or (value == low and not rule["low_inclusive"]))
    if low is not None and high is not None and (too_low or value > high):
        opening = "[" if rule["low_inclusive"] else "("
        raise HyperparameterError(
            f"{name} must be in {opening}{low:g}, {high:g}], got {short_repr(value)}"
        )
    if too_low:
        relation = ">=" if rule["low_inclusive"] else ">"
        raise HyperparameterError(f"{name} must be {relation} {low:g}, got {short_repr(value)}")
    if high is not None and value > high:
        raise HyperparameterError(f"{name} must be <= {high:g}, got {short_repr(value)}")


@dataclass(frozen=True)
class Hyperparameters:
    """Settings shared by every policy (the paper's values by default, paper Sec. IV).

    Attributes:
        hidden_dim: width of every hidden layer of the MLPs.
        n_layers: number of hidden ReLU layers.
        learning_rate: Adam learning rate.
        weight_decay: Adam L2 weight decay.
        normalization: ``"standard"``, ``"paper"`` or ``"none"`` (:class:`sb3_decil.nn.Normalizer`).
        std_floor: smallest std, in raw units, used by ``"standard"`` normalization.
        seed: seeds weight initialization and, unless ``learn_from_demos`` gets its own,
            training; None draws fresh entropy.
    """

    hidden_dim: int = hyperparameter(256, low=1, high=65_536)
    n_layers: int = hyperparameter(4, low=1, high=64)
    learning_rate: float = hyperparameter(4e-4, low=0.0, low_inclusive=False)
    weight_decay: float = hyperparameter(1e-5, low=0.0)
    normalization: str = hyperparameter("standard", choices=NORMALIZATIONS)
    std_floor: float = hyperparameter(1e-2, low=0.0, low_inclusive=False)
    seed: int | None = hyperparameter(None, low=0, high=2**63 - 1)

    _hints: ClassVar[dict[type, dict[str, Any]]] = {}

    def __post_init__(self) -> None:
        hints = self._type_hints()
        for field in dataclasses.fields(self):
            kinds, is_sequence = _allowed_types(hints[field.name])
            value = getattr(self, field.name)
            rule = field.metadata.get("rule", NO_RULE)
            for old, new in rule["legacy"].items():
                if type(value) is type(old) and value == old:
                    value = new
            if is_sequence and value is not None:
                if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
                    raise HyperparameterError(
                        f"{field.name} must be a sequence, got {type(value).__name__} "
                        f"{short_repr(value)}"
                    )
                if len(value) > rule["max_length"]:
                    raise HyperparameterError(
                        f"{field.name} must have at most {rule['max_length']} entries, got "
                        f"{len(value)}"
                    )
                element_kinds = tuple(k for k in kinds if k is not type(None))
                value = tuple(_coerce_scalar(field.name, v, element_kinds) for v in value)
                for element in value:
                    _check_rule(field.name, element, rule)
            else:
                value = _coerce_scalar(field.name, value, kinds)
                _check_rule(field.name, value, rule)
            object.__setattr__(self, field.name, value)
        self.check()

    @classmethod
    def _type_hints(cls) -> dict[str, Any]:
        if cls not in Hyperparameters._hints:
            Hyperparameters._hints[cls] = typing.get_type_hints(cls)
        return Hyperparameters._hints[cls]

    def check(self) -> None:
        """Checks across fields; subclasses extend it (raise
        :class:`~sb3_decil.errors.HyperparameterError`)."""

    @classmethod
    def check_declaration(cls, owner: str, reserved: set[str]) -> None:
        """TypeError naming the mistake when the class cannot serve as the settings of policy
        class ``owner``: fields declared without ``@dataclass(frozen=True)`` (they would be
        dropped), a field without a default or of a type a checkpoint cannot store, a name in
        ``reserved`` (an attribute the policy sets itself) or starting with ``_``, defaults that
        its own checks refuse."""
        where = f"{owner}'s hyperparameters ({cls.__qualname__})"
        if "__dataclass_fields__" not in vars(cls) and inspect.get_annotations(cls):
            raise TypeError(f"{where}: decorate the class with @dataclass(frozen=True)")
        hints = cls._type_hints()
        for field in dataclasses.fields(cls):
            if field.default is dataclasses.MISSING:
                raise TypeError(f"{where}: {field.name!r} needs a default (hyperparameter(...))")
            if field.name.startswith("_") or field.name in reserved:
                raise TypeError(
                    f"{where}: {field.name!r} is a name the policy uses itself; rename the setting"
                )
            kinds, _ = _allowed_types(hints[field.name])
            if not all(kind in SETTING_TYPES for kind in kinds):
                raise TypeError(
                    f"{where}: {field.name!r} is annotated {hints[field.name]}; a setting is an "
                    "int, float, bool, str, None or a tuple of those"
                )
        try:
            cls()
        except HyperparameterError as error:
            raise TypeError(f"{where}: the defaults are refused: {error}") from error

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The setting names, in declaration order."""
        return tuple(field.name for field in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls: type[HyperparametersT], values: dict[str, Any]) -> HyperparametersT:
        """Build from keyword values; unknown names raise
        :class:`~sb3_decil.errors.HyperparameterError`."""
        unknown = sorted(set(values) - set(cls.names()))
        if unknown:
            raise HyperparameterError(
                f"unknown hyperparameter(s) {unknown} for {cls.__name__}; "
                f"allowed: {list(cls.names())}"
            )
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able values (tuples as lists)."""
        return {
            name: list(value) if isinstance(value, tuple) else value
            for name, value in ((f.name, getattr(self, f.name)) for f in dataclasses.fields(self))
        }
