"""``ImitationPolicy``'s own rules: settings as read-only attributes, and a load that lets a
subclass's bug surface as that bug (no check that switches itself off)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from gymnasium import spaces

from sb3_decil import BC, DeCIL, load_policy
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter
from tests.helpers import TINY, box_space


class FailsToBuild(BC):
    """BC whose ``_build`` has a bug that shows only once ``broken`` is set."""

    broken = False

    def _build(self) -> None:
        if type(self).broken:
            raise ZeroDivisionError("a bug in _build")
        super()._build()


def test_a_bug_in_a_subclass_surfaces_as_that_bug_on_load(tmp_path):
    policy = FailsToBuild(box_space(3), box_space(2), seed=0, **TINY)
    policy.save(tmp_path / "p.safetensors")
    FailsToBuild.broken = True
    try:
        with pytest.raises(ZeroDivisionError, match="a bug in _build"):
            load_policy(tmp_path / "p.safetensors")
    finally:
        FailsToBuild.broken = False
    assert isinstance(load_policy(tmp_path / "p.safetensors"), FailsToBuild)


def test_settings_are_the_hyperparameters_and_stay_out_of_the_instance_dict():
    policy = DeCIL(box_space(3), box_space(2), seed=0, noise_std=0.3, **TINY)
    assert policy.noise_std == policy.hyperparameters.noise_std == 0.3
    assert "noise_std" not in vars(policy) and "hyperparameters" not in vars(policy)
    with pytest.raises(AttributeError, match="noise_std is a hyperparameter.*DeCIL"):
        policy.noise_std = 0.1
    policy.set_inference("filter")
    assert policy.inference == "filter"
    assert policy.hyperparameters == dataclasses.replace(
        DeCIL(box_space(3), box_space(2), seed=0, noise_std=0.3, **TINY).hyperparameters,
        inference="filter",
    )


def test_a_setting_that_hides_an_attribute_is_refused_when_the_class_is_defined():
    @dataclasses.dataclass(frozen=True)
    class Clashing(Hyperparameters):
        predict: int = hyperparameter(1)

    with pytest.raises(TypeError, match="hyperparameter 'predict' hides an attribute"):

        class Clash(BC):  # noqa: F841 - defining it is the test
            Hyperparameters = Clashing


def test_a_submodule_named_like_a_setting_is_what_the_attribute_reads():
    @dataclasses.dataclass(frozen=True)
    class Named(Hyperparameters):
        head: str = hyperparameter("linear")

    class WithHead(BC):
        Hyperparameters = Named

        def _build(self) -> None:
            super()._build()
            self.head = torch.nn.Linear(self.obs_dim, self.act_dim)

    policy = WithHead(box_space(3), box_space(2), seed=0, **TINY)
    assert isinstance(policy.head, torch.nn.Linear)
    assert policy.hyperparameters.head == "linear"


def test_forward_keeps_the_graph_as_sb3s_forward_does():
    policy = BC(box_space(3), box_space(2), seed=0, **TINY)
    obs = torch.ones(5, 3, requires_grad=True)
    with pytest.warns(UserWarning, match="not trained yet"):
        policy(obs).sum().backward()
    assert obs.grad is not None and obs.grad.shape == (5, 3)


class MyBC(BC):
    """Inherits BC's loss, but has not said that it handles logits."""


def test_support_for_discrete_actions_is_declared_by_each_class_itself():
    assert BC.supports_discrete_actions and not MyBC.supports_discrete_actions
    with pytest.raises(ValueError, match="MyBC supports only gymnasium.spaces.Box action spaces"):
        MyBC(box_space(3), spaces.Discrete(2))
