"""Hyperparameter declarations: coercion, validation, round trips, and the policy registry."""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np
import pytest

from sb3_decil import BC, DeCIL, DiffusionPolicy, HyperparameterError, ImitationPolicy, StableBC
from sb3_decil.policies import POLICY_CLASSES, hyperparameter, policy_class
from sb3_decil.policies.base import INSTANCE_ATTRIBUTES
from sb3_decil.policies.decil import DeCILHyperparameters
from sb3_decil.policies.hyperparameters import Hyperparameters
from tests.helpers import TINY, box_space

SPACES = (box_space(4), box_space(2))


def test_numpy_scalars_become_python_numbers_and_save(tmp_path):
    policy = DeCIL(*SPACES, hidden_dim=np.int64(8), noise_std=np.float32(0.25), seed=np.int64(3))
    assert type(policy.hidden_dim) is int and type(policy.noise_std) is float
    assert policy.seed == 3 and policy.noise_std == pytest.approx(0.25)
    assert policy.hyperparameters.to_dict()["hidden_dim"] == 8


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"noise_std": float("nan")}, "noise_std must be finite"),
        ({"noise_std": float("inf")}, "noise_std must be finite"),
        ({"learning_rate": -1.0}, r"learning_rate must be > 0"),
        ({"learning_rate": 0.0}, r"learning_rate must be > 0"),
        ({"hidden_dim": 8.5}, "hidden_dim must be int"),
        ({"hidden_dim": True}, "hidden_dim must be int"),
        ({"hidden_dim": "8"}, "hidden_dim must be int"),
        ({"residual": 1}, "residual must be str"),
        ({"variant": "both"}, r"variant must be one of \('state_only', 'joint'\)"),
        ({"action_loss_weight": 1.5}, r"action_loss_weight must be in \[0, 1\]"),
        ({"seed": -1}, r"seed must be in \[0, "),
        ({"bogus": 1}, r"unknown hyperparameter\(s\) \['bogus'\]"),
    ],
)
def test_bad_hyperparameters_raise_a_named_error(kwargs, match):
    with pytest.raises(HyperparameterError, match=match):
        DeCIL(*SPACES, **kwargs)


def test_the_named_error_is_both_a_value_and_a_type_error():
    assert issubclass(HyperparameterError, ValueError) and issubclass(
        HyperparameterError, TypeError
    )


def test_sequences_and_cross_field_checks():
    assert StableBC(*SPACES, controlled_dims=np.array([0, 1]), **TINY).controlled_dims == (0, 1)
    with pytest.raises(HyperparameterError, match="controlled_dims must be >= 0"):
        StableBC(*SPACES, controlled_dims=[-1, 0])
    with pytest.raises(HyperparameterError, match="controlled_dims must be a sequence"):
        StableBC(*SPACES, controlled_dims="01")
    with pytest.raises(HyperparameterError, match="diffuse_next_state must be bool"):
        DiffusionPolicy(*SPACES, diffuse_next_state=1)
    with pytest.raises(HyperparameterError, match=r"n_inference_steps must be in \[1, 20\]"):
        DiffusionPolicy(*SPACES, n_diffusion_steps=20, n_inference_steps=21)


def test_round_trip_and_defaults():
    config = DeCILHyperparameters(noise_std=0.3, seed=1)
    assert DeCILHyperparameters.from_dict(config.to_dict()) == config
    assert DeCILHyperparameters().noise_std == 0.2  # the documented default
    assert (
        "noise_std" in DeCILHyperparameters.names() and "hidden_dim" in DeCILHyperparameters.names()
    )


def test_signature_lists_every_hyperparameter():
    parameters = inspect.signature(DeCIL).parameters
    assert list(parameters)[:2] == ["observation_space", "action_space"]
    assert parameters["noise_std"].default == 0.2 and parameters["device"].default == "auto"
    assert set(DeCILHyperparameters.names()) <= set(parameters)


def test_registry_uses_qualified_names_and_refuses_overwrites():
    assert POLICY_CLASSES["sb3_decil.BC"] is BC and BC.registry_name == "sb3_decil.BC"
    assert policy_class("decil") is DeCIL and policy_class("sb3_decil.DeCIL") is DeCIL
    first = type("Mine", (BC,), {"__module__": "users_module", "__qualname__": "Mine"})
    try:
        assert policy_class("users_module.Mine") is first
        again = type("Mine", (BC,), {"__module__": "users_module", "__qualname__": "Mine"})
        assert policy_class("users_module.Mine") is again  # a re-run definition replaces itself
        with pytest.raises(TypeError, match="already registered"):
            type("Other", (BC,), {"__module__": "sb3_decil.extra", "__qualname__": "BC"})
        assert policy_class("BC") is BC
    finally:
        del POLICY_CLASSES["users_module.Mine"]


def test_a_user_class_named_like_a_builtin_does_not_replace_it():
    user_bc = type("BC", (BC,), {"__module__": "users_module"})
    try:
        assert policy_class("BC") is BC and policy_class("users_module.BC") is user_bc
    finally:
        del POLICY_CLASSES["users_module.BC"]


def test_abstract_classes_are_not_registered():
    assert ImitationPolicy.__name__ not in {cls.__name__ for cls in POLICY_CLASSES.values()}


def test_a_contributor_class_cannot_take_a_builtin_name_in_another_case():
    with pytest.raises(TypeError, match="'sb3_decil.DeCIL' is already registered"):
        type("Decil", (BC,), {"__module__": "sb3_decil.policies.mine", "__qualname__": "Decil"})
    assert "sb3_decil.Decil" not in POLICY_CLASSES
    assert policy_class("DeCIL") is DeCIL and policy_class("decil") is DeCIL


def _policy_class_with(hyperparameters: type, name: str) -> type:
    namespace = {"Hyperparameters": hyperparameters, "__module__": "users_module"}
    return type(name, (BC,), namespace)


@pytest.mark.parametrize(
    ("declaration", "match"),
    [
        ("obs_dim: int = hyperparameter(3)", "'obs_dim' is a name the policy uses itself"),
        ("device: str = hyperparameter('cpu')", "'device' is a name the policy uses itself"),
        ("training: bool = hyperparameter(True)", "'training' is a name the policy uses"),
        ("env_id: str = hyperparameter('x')", "'env_id' is a name the policy uses itself"),
        ("_scale: float = hyperparameter(1.0)", "'_scale' is a name the policy uses itself"),
        ("sizes: list = hyperparameter(None)", "'sizes' is annotated <class 'list'>"),
        ("delta: float = None", "the defaults are refused: delta must not be None"),
        ("delta: float = hyperparameter(-1.0, low=0.0)", "the defaults are refused: delta"),
    ],
)
def test_a_settings_class_that_cannot_work_is_refused_where_it_is_declared(declaration, match):
    namespace: dict = {"hyperparameter": hyperparameter, "Hyperparameters": Hyperparameters}
    exec(f"class HP(Hyperparameters):\n    {declaration}\n", namespace)  # noqa: S102
    settings = dataclass(frozen=True)(namespace["HP"])
    with pytest.raises(TypeError, match=match):
        _policy_class_with(settings, "Refused")
    assert "users_module.Refused" not in POLICY_CLASSES


def test_settings_declared_without_dataclass_are_refused_and_plain_fields_are_type_checked():
    class Forgotten(Hyperparameters):  # no @dataclass: its field would be dropped
        delta: float = hyperparameter(1.0)

    with pytest.raises(TypeError, match=r"decorate the class with @dataclass\(frozen=True\)"):
        _policy_class_with(Forgotten, "Undecorated")

    @dataclass(frozen=True)
    class Plain(Hyperparameters):
        delta: float = 1.0

    cls = _policy_class_with(Plain, "PlainField")
    try:
        assert cls(*SPACES, delta=2).delta == 2.0
        with pytest.raises(HyperparameterError, match="delta must be float"):
            cls(*SPACES, delta="big")
    finally:
        del POLICY_CLASSES["users_module.PlainField"]


def test_the_reserved_names_cover_what_every_policy_sets_on_itself():
    """A base-class attribute added without its name in INSTANCE_ATTRIBUTES would let a setting
    of that name break every policy of its class."""
    policy = BC(*SPACES, **TINY)
    set_on_itself = {name for name in vars(policy) if not name.startswith("_")}
    assert set_on_itself | {"obs_normalizer", "action_normalizer", "device"} <= INSTANCE_ATTRIBUTES
