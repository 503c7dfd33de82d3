"""A policy class that overrides a public ImitationPolicy method keeps the base's parameters,
in the base's order and with its defaults (a call written for any policy means the same for
each), and adds its own after them."""

from __future__ import annotations

import inspect

import pytest

import sb3_decil.algorithms  # noqa: F401  (registers DART and MOReL)
from sb3_decil.policies.base import POLICY_CLASSES, ImitationPolicy, builtin_policy_names

BUILTINS = [POLICY_CLASSES["sb3_decil." + name] for name in builtin_policy_names()]
METHODS = ["learn_from_demos", "predict", "save"]


def parameters(function: object) -> list[tuple[str, object, object]]:
    """``function``'s parameters as (name, kind, default)."""
    return [(p.name, p.kind, p.default) for p in inspect.signature(function).parameters.values()]


def base_is_prefix(method: object, base: object) -> bool:
    """Whether ``method`` takes ``base``'s parameters first, as ``base`` does."""
    ours, theirs = parameters(method), parameters(base)
    return ours[: len(theirs)] == theirs


@pytest.mark.parametrize("cls", BUILTINS, ids=lambda cls: cls.__name__)
@pytest.mark.parametrize("name", METHODS)
def test_an_override_keeps_the_base_parameters_first(cls: type, name: str) -> None:
    assert base_is_prefix(getattr(cls, name), getattr(ImitationPolicy, name))


def test_a_reordered_override_shows() -> None:
    def base(self: object, demos: object, n_epochs: int | None = None, steps: int = 1) -> None: ...

    def extended(
        self: object, demos: object, n_epochs: int | None = None, steps: int = 1, extra: int = 0
    ) -> None: ...

    def reordered(
        self: object, demos: object, n_epochs: int | None = None, extra: int = 0, steps: int = 1
    ) -> None: ...

    assert base_is_prefix(extended, base)
    assert not base_is_prefix(reordered, base)
