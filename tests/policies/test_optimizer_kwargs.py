"""``optimizer_kwargs``: the training's Adam settings (e.g. ``fused=True``); the default trains
to the bit as the plain ``torch.optim.Adam(params, lr, weight_decay)`` did."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sb3_decil import BC, DeCIL, Demos, load_policy
from sb3_decil.errors import HyperparameterError
from sb3_decil.trainer import learn_many
from tests.helpers import TINY, box_space

OBS, ACT = 4, 2


@pytest.fixture(scope="module")
def demos() -> Demos:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(301, OBS)).astype(np.float32)
    return Demos.from_arrays(obs[:-1], np.tanh(obs[:-1, :ACT]), obs[1:])


def _trained(demos: Demos, cls: type = BC, **kwargs) -> dict[str, torch.Tensor]:
    policy = cls(box_space(OBS), box_space(ACT), seed=0, **TINY, **kwargs)
    policy.learn_from_demos(demos, gradient_steps=40, batch_size=32)
    return policy.state_dict()


class PlainAdam(BC):
    """BC with the optimizer as it was built before ``optimizer_kwargs``."""

    def configure_optimizers(self) -> list[torch.optim.Optimizer]:
        return [
            torch.optim.Adam(
                self.parameters(), lr=self.learning_rate, weight_decay=self.weight_decay
            )
        ]


def _max_difference(a: dict, b: dict) -> float:
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def test_the_default_trains_to_the_bit_as_plain_adam_and_fused_agrees_closely(demos):
    default = _trained(demos)
    assert _max_difference(default, _trained(demos, PlainAdam)) == 0.0
    fused = _trained(demos, optimizer_kwargs={"fused": True})
    assert 0.0 < _max_difference(default, fused) < 1e-4  # another kernel, the same updates
    slow = _trained(demos, optimizer_kwargs={"betas": (0.5, 0.6)})
    assert _max_difference(default, slow) > 1e-3  # the settings are honoured


def test_the_optimizer_gets_the_settings_and_learn_many_keeps_them(demos):
    policy = DeCIL(box_space(OBS), box_space(ACT), seed=0, optimizer_kwargs={"fused": True}, **TINY)
    (optimizer,) = policy.configure_optimizers()
    assert optimizer.defaults["fused"] is True and optimizer.defaults["lr"] == policy.learning_rate
    policies = [
        BC(box_space(OBS), box_space(ACT), seed=s, optimizer_kwargs={"betas": (0.5, 0.6)}, **TINY)
        for s in range(2)
    ]
    plain = [BC(box_space(OBS), box_space(ACT), seed=s, **TINY) for s in range(2)]
    for group in (policies, plain):
        learn_many(group, [demos, demos], gradient_steps=20, batch_size=32)
    assert _max_difference(policies[0].state_dict(), plain[0].state_dict()) > 1e-3


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"lr": 1e-3}, "learning_rate and weight_decay are hyperparameters"),
        ({"momentum": 0.9}, "not among torch.optim.Adam's settings"),
        ({"eps": -1.0}, "refuses"),
        ({"betas": 0.9}, "refuses"),
        (["fused"], "must be a dict"),
    ],
)
def test_bad_optimizer_kwargs_are_refused_when_the_policy_is_built(kwargs, message):
    with pytest.raises(HyperparameterError, match=message):
        BC(box_space(OBS), box_space(ACT), optimizer_kwargs=kwargs, **TINY)


def test_checkpoints_do_not_store_them(tmp_path, demos):
    policy = BC(box_space(OBS), box_space(ACT), seed=0, optimizer_kwargs={"fused": True}, **TINY)
    policy.learn_from_demos(demos, gradient_steps=2)
    policy.save(tmp_path / "bc.safetensors")
    assert load_policy(tmp_path / "bc.safetensors").optimizer_kwargs == {}
