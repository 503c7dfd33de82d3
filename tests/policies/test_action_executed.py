"""Transitions whose next state did not follow the labelled action (DAgger's learner steps):
every next-state target skips them, the action terms keep them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sb3_decil import DeCIL, Demos, DiffusionPolicy, JointBC, MOReL, StableBC
from sb3_decil.data import TransitionBatch
from tests.helpers import POLICY_FACTORIES, SUPERVISED_POLICIES, TINY, box_space, random_batch

OBS_DIM, ACT_DIM = 4, 2

"""The harness's supervised methods (its RL-inner-loop ones cost seconds per call)."""


def _with_mask(batch: TransitionBatch, executed, next_obs=None) -> TransitionBatch:
    return TransitionBatch(
        batch.obs,
        batch.act,
        batch.next_obs if next_obs is None else next_obs,
        None if executed is None else torch.as_tensor(executed),
    )


def test_next_state_mse_averages_over_executed_rows_only():
    batch = random_batch(OBS_DIM, ACT_DIM, n=6)
    predicted = torch.randn(6, OBS_DIM, requires_grad=True)
    executed = [True, False, True, True, False, True]
    rows = torch.tensor(executed)
    masked = _with_mask(batch, executed).next_state_mse(predicted)
    expected = torch.nn.functional.mse_loss(predicted[rows], batch.next_obs[rows])
    torch.testing.assert_close(masked, expected)
    torch.testing.assert_close(
        batch.next_state_mse(predicted),
        torch.nn.functional.mse_loss(predicted, batch.next_obs),
    )
    none = _with_mask(batch, [False] * 6).next_state_mse(predicted)
    assert float(none.detach()) == 0.0 and none.requires_grad
    assert _with_mask(batch, executed)[torch.tensor([1, 2])].action_executed.tolist() == [
        False,
        True,
    ]


NEXT_STATE_PARTS = {
    "JointBC": (lambda o, a: JointBC(o, a, **TINY), "state_loss"),
    "DeCIL": (lambda o, a: DeCIL(o, a, **TINY), "dynamics_loss"),
    "DeCIL-joint": (lambda o, a: DeCIL(o, a, variant="joint", **TINY), "dynamics_loss"),
    "StableBC-learned": (
        lambda o, a: StableBC(o, a, dynamics="learned", penalty_rows=4, **TINY),
        "dynamics_loss",
    ),
    "MOReL": (lambda o, a: MOReL(o, a, **TINY), "dynamics_loss"),
}


@pytest.mark.parametrize("name", sorted(NEXT_STATE_PARTS))
def test_next_state_terms_ignore_the_next_state_of_learner_rows(name):
    make, part = NEXT_STATE_PARTS[name]
    policy = make(box_space(OBS_DIM), box_space(ACT_DIM))
    batch = random_batch(OBS_DIM, ACT_DIM, n=8)
    executed = torch.tensor([True, False] * 4)
    other = torch.where(executed[:, None], batch.next_obs, batch.next_obs + 50.0)
    policy._prepare(batch)
    parts = [
        policy.compute_loss(
            _with_mask(batch, executed, next_obs), torch.Generator().manual_seed(0)
        )[1]
        for next_obs in (batch.next_obs, other)
    ]
    torch.testing.assert_close(parts[0][part], parts[1][part])
    unmasked = policy.compute_loss(_with_mask(batch, None, other), torch.Generator().manual_seed(0))
    # without the mask the jump of 50 counts
    assert float(unmasked[1][part].detach()) > float(parts[1][part].detach()) + 1.0
    none = policy.compute_loss(
        _with_mask(batch, torch.zeros(8, dtype=torch.bool)), torch.Generator().manual_seed(0)
    )[1]
    if name != "DeCIL-joint":  # the joint dynamics model also predicts the action
        assert float(none[part].detach()) == 0.0


def test_diffusion_next_state_block_ignores_learner_rows():
    policy = DiffusionPolicy(
        box_space(OBS_DIM), box_space(ACT_DIM), diffuse_next_state=True, **TINY
    )
    batch = random_batch(OBS_DIM, ACT_DIM, n=8)
    everything = torch.ones(8, dtype=torch.bool)
    with torch.no_grad():
        losses = [
            float(policy.compute_loss(_with_mask(batch, m), torch.Generator().manual_seed(0))[0])
            for m in (None, everything, torch.tensor([True, False] * 4))
        ]
    assert losses[0] == pytest.approx(losses[1]) and losses[2] != pytest.approx(losses[0])
    # with a zero noise prediction the loss is the mean squared noise over the entries kept:
    # every action dim, and the next-state dims of the executed rows only
    policy.predict_noise = lambda noisy, obs, t: torch.zeros_like(noisy)
    executed = torch.tensor([True, False] * 4)
    loss = policy.compute_loss(_with_mask(batch, executed), torch.Generator().manual_seed(0))[0]
    generator = torch.Generator().manual_seed(0)
    torch.randint(0, policy.n_diffusion_steps, (8,), generator=generator)
    noise = torch.randn(8, ACT_DIM + OBS_DIM, generator=generator)
    kept = torch.ones(8, ACT_DIM + OBS_DIM, dtype=torch.bool)
    kept[:, ACT_DIM:] = executed[:, None]
    torch.testing.assert_close(loss, noise[kept].square().mean())


@pytest.mark.parametrize("name", SUPERVISED_POLICIES)
def test_every_policy_learns_from_demos_with_learner_rows(name):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(40, OBS_DIM))
    demos = Demos.from_arrays(
        obs,
        rng.normal(size=(40, ACT_DIM)),
        obs + 0.1,
        np.repeat(np.arange(4), 10),
        action_executed=rng.random(40) < 0.5,
    )
    policy = POLICY_FACTORIES[name](box_space(OBS_DIM), box_space(ACT_DIM), seed=0, **TINY)
    log = policy.learn_from_demos(demos, n_epochs=2, batch_size=16)
    assert log[-1]["steps"] == 6 and np.isfinite(log[-1]["loss"])
