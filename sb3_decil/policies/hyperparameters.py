"""Hyperparameters: one frozen dataclass per method, validated once, stored in checkpoints.

A method declares its settings as fields made with :func:`hyperparameter` (default, allowed
range or choices). Construction coerces numpy scalars to Python numbers, checks type,
finiteness and range of every field, and raises :class:`HyperparameterError` naming the field.
The same declaration is what ``save`` writes and what ``load`` validates before building any
network.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np

from sb3_decil.errors import HyperparameterError
from sb3_decil.nn import NORMALIZATIONS

HyperparametersT = TypeVar("HyperparametersT", bound="Hyperparameters")


def hyperparameter(
    default: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    choices: Sequence[Any] | None = None,
    legacy: dict[Any, Any] | None = None,
) -> Any:
    """A dataclass field with its validation rule: ``low <= value <= high`` (``low < value``
    when not ``low_inclusive``) for numbers and their sequences, or membership in ``choices``.
    ``legacy`` maps values of an older declaration (e.g. ``{True: "next_state"}``) to current
    ones, so checkpoints that store them still load."""
    rule: dict[str, Any] = {
        "low": low, "high": high, "low_inclusive": low_inclusive, "choices": choices
    }
    rule["legacy"] = legacy or {}
    return dataclasses.field(default=default, metadata={"rule": rule})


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
        number = float(value)
        if not math.isfinite(number):
            raise HyperparameterError(f"{name} must be finite, got {value!r}")
        return number
    if str in kinds and isinstance(value, str):
        return value
    wanted = " or ".join("None" if k is type(None) else k.__name__ for k in kinds)
    raise HyperparameterError(f"{name} must be {wanted}, got {type(value).__name__} {value!r}")


def _check_rule(name: str, value: Any, rule: dict[str, Any]) -> None:
    if value is None:
        return
    if rule["choices"] is not None and value not in rule["choices"]:
        raise HyperparameterError(f"{name} must be one of {tuple(rule['choices'])}, got {value!r}")
    low, high = rule["low"], rule["high"]
    too_low = low is not None and (value < low or (value == low and not rule["low_inclusive"]))
    if low is not None and high is not None and (too_low or value > high):
        opening = "[" if rule["low_inclusive"] else "("
        raise HyperparameterError(f"{name} must be in {opening}{low:g}, {high:g}], got {value!r}")
    if too_low:
        relation = ">=" if rule["low_inclusive"] else ">"
        raise HyperparameterError(f"{name} must be {relation} {low:g}, got {value!r}")
    if high is not None and value > high:
        raise HyperparameterError(f"{name} must be <= {high:g}, got {value!r}")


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
            rule = field.metadata.get("rule", {})
            for old, new in rule.get("legacy", {}).items():
                if type(value) is type(old) and value == old:
                    value = new
            if is_sequence and value is not None:
                if isinstance(value, str | bytes) or not isinstance(value, Sequence | np.ndarray):
                    raise HyperparameterError(
                        f"{field.name} must be a sequence, got {type(value).__name__} {value!r}"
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
        """Checks across fields; subclasses extend it (raise :class:`HyperparameterError`)."""

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The setting names, in declaration order."""
        return tuple(field.name for field in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls: type[HyperparametersT], values: dict[str, Any]) -> HyperparametersT:
        """Build from keyword values; unknown names raise :class:`HyperparameterError`."""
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
