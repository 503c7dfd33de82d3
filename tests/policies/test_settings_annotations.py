"""A policy class annotates the settings it reads as attributes (``self.hidden_dim``: the type
checker sees them through these annotations, the values come from ``hyperparameters``); each
such annotation states the type its Hyperparameters declare for that setting."""

from __future__ import annotations

import dataclasses

import pytest

import sb3_decil.algorithms  # noqa: F401  (registers DART and MOReL)
from sb3_decil import BC
from sb3_decil.policies.base import POLICY_CLASSES, builtin_policy_names

BUILTINS = [POLICY_CLASSES["sb3_decil." + name] for name in builtin_policy_names()]


def annotated_settings(cls: type) -> tuple[dict[str, str], dict[str, str]]:
    """(the settings annotated on ``cls`` or its bases -> their annotation, the same settings
    -> the type ``cls.Hyperparameters`` declares), annotations as written (strings)."""
    declared = {field.name: field.type for field in dataclasses.fields(cls.Hyperparameters)}
    annotated: dict[str, str] = {}
    for klass in reversed(cls.__mro__):  # a subclass's annotation wins
        annotated.update(klass.__dict__.get("__annotations__", {}))
    annotated = {name: kind for name, kind in annotated.items() if name in declared}
    return annotated, {name: declared[name] for name in annotated}


@pytest.mark.parametrize("cls", BUILTINS, ids=lambda cls: cls.__name__)
def test_annotated_settings_have_the_declared_types(cls: type) -> None:
    annotated, declared = annotated_settings(cls)
    assert "hidden_dim" in annotated  # the shared settings, annotated on ImitationPolicy
    assert annotated == declared


def test_a_mismatched_annotation_shows() -> None:
    stand_in = type("StandIn", (), {"Hyperparameters": BC.Hyperparameters})
    stand_in.__annotations__ = {"hidden_dim": "float", "n_layers": "int", "buffer": "Tensor"}
    annotated, declared = annotated_settings(stand_in)
    assert annotated == {"hidden_dim": "float", "n_layers": "int"}  # settings only
    assert annotated != declared
    assert declared == {"hidden_dim": "int", "n_layers": "int"}
