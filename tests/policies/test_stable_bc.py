"""Method tests of StableBC."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sb3_decil import BC, HyperparameterError, StableBC, load_policy
from sb3_decil.policies.stable_bc import batched_jacobian, positive_eigen_mass
from tests.helpers import TINY, box_space, random_batch


def test_stable_bc_jacobian_matches_finite_differences():
    policy = StableBC(box_space(4), box_space(2), controlled_dims=[0, 1], seed=0, **TINY).double()
    x = torch.randn(5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    jacobian = batched_jacobian(policy.actor, x)
    assert jacobian.shape == (5, 2, 4)
    eps = 1e-6
    with torch.no_grad():
        columns = [
            (policy.actor(x + eps * e) - policy.actor(x - eps * e)) / (2 * eps)
            for e in torch.eye(4, dtype=torch.float64)
        ]
    torch.testing.assert_close(jacobian, torch.stack(columns, dim=2), atol=1e-7, rtol=1e-6)


def test_positive_eigen_mass_of_non_symmetric_matrices_and_its_gradient():
    # eigenvalues 1 +- 2i (real parts 1 + 1), and -3, 2 (upper triangular): mass 2 each.
    rotation = torch.tensor(
        [[[1.0, -2.0], [2.0, 1.0]], [[-3.0, 5.0], [0.0, 2.0]]], dtype=torch.float64
    )
    torch.testing.assert_close(
        positive_eigen_mass(rotation), torch.tensor([2.0, 2.0], dtype=torch.float64)
    )
    matrices = torch.randn(3, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    matrices = (matrices + 2 * torch.eye(3, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(positive_eigen_mass, (matrices,))


def test_a_defective_jacobian_keeps_its_value_without_failing_the_backward_pass():
    # [[0, 1], [-1, 2]]: eigenvalue 1 twice with one eigenvector (a singular eigenvector
    # matrix, on which torch's eigvals backward raises); the other row is ordinary.
    matrices = torch.tensor([[[0.0, 1.0], [-1.0, 2.0]], [[0.5, 0.2], [0.1, -0.3]]])
    matrices.requires_grad_()
    mass = positive_eigen_mass(matrices)
    mass.sum().backward()
    torch.testing.assert_close(mass[0], torch.tensor(2.0), atol=1e-5, rtol=0)
    ordinary = matrices[1:].detach().clone().requires_grad_()
    torch.relu(torch.linalg.eigvals(ordinary).real).sum().backward()
    torch.testing.assert_close(matrices.grad[1:], ordinary.grad)
    assert torch.equal(matrices.grad[0], torch.zeros(2, 2))


def test_stable_bc_penalty_is_differentiable_and_changes_weights():
    policy = StableBC(box_space(4), box_space(2), controlled_dims=[0, 1], seed=0, **TINY)
    obs = torch.randn(256, 4, generator=torch.Generator().manual_seed(0))
    terms = policy.stability_penalty(obs)
    assert set(terms) == {"eigen_penalty", "coupling_penalty"}
    assert terms["eigen_penalty"] > 0 and terms["coupling_penalty"] > 0
    before = {k: v.detach().clone() for k, v in policy.actor.state_dict().items()}
    optimizer = torch.optim.SGD(policy.parameters(), lr=0.1)
    for name in ("coupling_penalty", "eigen_penalty"):
        optimizer.zero_grad()
        policy.stability_penalty(obs)[name].backward()
        grads = {n: p.grad for n, p in policy.actor.named_parameters()}
        assert grads.pop("head.bias") is None  # the one weight that J does not depend on
        assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
        assert all(g.abs().sum() > 0 for g in grads.values())
    optimizer.step()  # a step on the eigen term alone
    assert any(not torch.equal(before[k], v) for k, v in policy.actor.state_dict().items())
    assert policy.stability_penalty(obs)["eigen_penalty"] < terms["eigen_penalty"]


def test_stable_bc_loss_is_bc_plus_weighted_penalties():
    policy = StableBC(
        box_space(4),
        box_space(2),
        controlled_dims=[1, 3],
        eigen_weight=2.0,
        coupling_weight=0.5,
        seed=0,
    )
    batch = random_batch()
    loss, parts = policy.compute_loss(batch, torch.Generator())
    torch.testing.assert_close(parts["bc_loss"], F.mse_loss(policy.actor(batch.obs), batch.act))
    jacobian = batched_jacobian(policy.actor, batch.obs)
    torch.testing.assert_close(
        parts["eigen_penalty"], positive_eigen_mass(jacobian[:, :, [1, 3]]).mean()
    )
    torch.testing.assert_close(
        parts["coupling_penalty"], torch.linalg.matrix_norm(jacobian[:, :, [0, 2]]).mean()
    )
    torch.testing.assert_close(
        loss, parts["bc_loss"] + 2.0 * parts["eigen_penalty"] + 0.5 * parts["coupling_penalty"]
    )


def test_stable_bc_penalty_rows_subsamples_therandom_batch():
    policy = StableBC(
        box_space(4), box_space(2), controlled_dims=[0, 1], penalty_rows=8, seed=0, **TINY
    )
    batch = random_batch()
    _, parts = policy.compute_loss(batch, torch.Generator())
    expected = policy.stability_penalty(batch.obs[:8])
    torch.testing.assert_close(parts["eigen_penalty"], expected["eigen_penalty"])
    torch.testing.assert_close(parts["coupling_penalty"], expected["coupling_penalty"])
    with pytest.raises(ValueError, match="penalty_rows"):
        StableBC(box_space(4), box_space(2), controlled_dims=[0, 1], penalty_rows=0)


def test_stable_bc_controlled_dims_errors():
    with pytest.raises(
        HyperparameterError, match=r"needs controlled_dims.*controlled_dims=\[0, 1\]"
    ):
        StableBC(box_space(4), box_space(2))
    with pytest.raises(HyperparameterError, match="2 distinct dims"):
        StableBC(box_space(4), box_space(2), controlled_dims=[0])
    with pytest.raises(HyperparameterError, match="2 distinct dims"):
        StableBC(box_space(4), box_space(2), controlled_dims=[1, 1])
    with pytest.raises(HyperparameterError, match=r"in \[0, 4\)"):
        StableBC(box_space(4), box_space(2), controlled_dims=[0, 4])
    with pytest.raises(HyperparameterError, match="distinct dims"):
        StableBC(box_space(4), box_space(2), controlled_dims=[2, 2, 3], dynamics="learned")
    with pytest.raises(HyperparameterError, match=r"in \[0, 4\)"):
        StableBC(box_space(4), box_space(2), controlled_dims=[0, 1, 9], dynamics="learned")
    with pytest.raises(HyperparameterError, match="dynamics must be one of"):
        StableBC(box_space(4), box_space(2), dynamics="known")
    square = StableBC(
        box_space(3), box_space(3), **TINY
    )  # act_dim == obs_dim: every dim is controlled
    assert set(square.stability_penalty(torch.zeros(2, 3))) == {"eigen_penalty"}


def _mean_positive_mass(policy, demos) -> float:
    obs = policy.to_batch(demos).obs
    with torch.no_grad():
        jacobian = batched_jacobian(policy._act, obs)
    return float(positive_eigen_mass(jacobian[:, :, [0, 1]]).mean())


def test_trained_stable_bc_is_more_stable_than_bc(intersection_env, intersection_demos):
    spaces_ = (intersection_env.observation_space, intersection_env.action_space)
    bc = BC(*spaces_, hidden_dim=32, n_layers=2, seed=0)
    stable = StableBC(*spaces_, controlled_dims=[0, 1], hidden_dim=32, n_layers=2, seed=0)
    for policy in (bc, stable):
        policy.learn_from_demos(intersection_demos, n_epochs=300)
    bc_mass, stable_mass = (_mean_positive_mass(p, intersection_demos) for p in (bc, stable))
    # measured: BC 0.0165, StableBC 0.0005
    assert stable_mass < 0.25 * bc_mass, (bc_mass, stable_mass)


def test_learned_dynamics_penalty_on_controlled_block_matches_full_jacobian():
    full = StableBC(box_space(5), box_space(2), dynamics="learned", seed=0, **TINY).double()
    block = StableBC(
        box_space(5), box_space(2), dynamics="learned", controlled_dims=[3, 0, 1], seed=0, **TINY
    ).double()
    block.load_state_dict(full.state_dict())
    obs = torch.randn(6, 5, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    jacobian = batched_jacobian(full._closed_loop_increment, obs)  # (6, 5, 5)
    rows = jacobian[:, [3, 0, 1]][:, :, [3, 0, 1]]
    expected = torch.relu(torch.linalg.eigvals(rows).real).sum(-1).mean()
    torch.testing.assert_close(block.stability_penalty(obs)["eigen_penalty"], expected)
    assert not torch.allclose(full.stability_penalty(obs)["eigen_penalty"], expected)


def test_learned_dynamics_variant_trains_predicts_and_reloads(
    intersection_env, intersection_demos, tmp_path
):
    spaces_ = (intersection_env.observation_space, intersection_env.action_space)
    policy = StableBC(*spaces_, dynamics="learned", seed=0, **TINY)
    assert policy.dynamics_model.head.out_features == 4
    obs = torch.randn(8, 4, generator=torch.Generator().manual_seed(0))
    # the penalty trains the policy only: f's weights are detached in it
    policy.stability_penalty(obs)["eigen_penalty"].backward()
    assert all(p.grad is None for p in policy.dynamics_model.parameters())
    log = policy.learn_from_demos(intersection_demos, n_epochs=40, batch_size=64)
    assert {"bc_loss", "eigen_penalty", "dynamics_loss"} <= set(log[-1])
    assert "coupling_penalty" not in log[-1]
    assert log[-1]["dynamics_loss"] < log[0]["dynamics_loss"]
    actions, _ = policy.predict(intersection_demos.observations[:5])
    assert actions.shape == (5, 2) and np.all(np.isfinite(actions))
    path = tmp_path / "stable_learned.safetensors"
    policy.save(path)
    loaded = load_policy(path)
    assert type(loaded) is StableBC and loaded.dynamics == "learned"
    np.testing.assert_array_equal(loaded.predict(intersection_demos.observations[:5])[0], actions)
