"""The filter-candidates study: its candidates' mechanics, its quick run, resume and report."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from benchmarks import filter_candidates
from benchmarks.common import load_cells
from benchmarks.robustness import BLOCKS
from sb3_decil import DeCIL, Demos, IntersectionExpert
from sb3_decil.envs import INTERSECTION_ID
from tests.helpers import run_module


@pytest.fixture(scope="module")
def trained_filter() -> tuple[DeCIL, Demos]:
    env = gym.make(INTERSECTION_ID)
    demos = Demos.collect(env, IntersectionExpert(), 3, seed=0)
    policy = DeCIL(
        env.observation_space, env.action_space, inference="filter", hidden_dim=32, n_layers=2,
        seed=0,
    )  # fmt: skip
    policy.learn_from_demos(demos, n_epochs=5)
    return policy, demos


def _estimates(policy: DeCIL, observations: np.ndarray) -> np.ndarray:
    state, starts = None, np.array([True])
    out = []
    for obs in observations:
        _, state = policy.predict(obs[None], state=state, episode_start=starts)
        starts = np.array([False])
        out.append(state[0][0])
    return np.array(out)


def test_an_open_gate_is_the_filter_and_a_closed_one_follows_the_model(trained_filter):
    policy, demos = trained_filter
    noisy = demos.observations[:12] + np.random.default_rng(0).normal(0, 1, (12, demos.obs_dim))
    open_gate = filter_candidates._with_filter_step(
        policy, filter_candidates._gated(torch.full((demos.obs_dim,), 50.0))
    )
    np.testing.assert_allclose(_estimates(open_gate, noisy), _estimates(policy, noisy), atol=1e-5)
    closed = filter_candidates._with_filter_step(
        policy, filter_candidates._gated(torch.full((demos.obs_dim,), -50.0))
    )
    estimates = _estimates(closed, noisy)
    # a closed gate ignores every observation after the first
    other = noisy.copy()
    other[1:] += 5.0
    np.testing.assert_allclose(_estimates(closed, other), estimates, atol=1e-5)
    assert not np.allclose(_estimates(policy, other), _estimates(policy, noisy), atol=1e-3)


def test_iterating_corrects_twice(trained_filter):
    policy, demos = trained_filter
    twice = filter_candidates._with_filter_step(policy, filter_candidates._iterate2)
    noisy = demos.observations[:6] + np.random.default_rng(1).normal(0, 1, (6, demos.obs_dim))
    once_estimates, twice_estimates = _estimates(policy, noisy), _estimates(twice, noisy)
    np.testing.assert_allclose(twice_estimates[0], once_estimates[0])  # x_hat_0 = o_0 for both
    assert not np.allclose(twice_estimates[1:], once_estimates[1:], atol=1e-4)


def test_tuning_through_the_recursion_lowers_its_loss_and_moves_the_gate(trained_filter):
    policy, demos = trained_filter
    variants = filter_candidates.candidates(policy, demos, steps=60, seed=0)
    tuned = variants["unrolled"]
    generator = torch.Generator().manual_seed(5)
    rows = torch.arange(filter_candidates.WINDOW)[None] + torch.tensor([[0], [20], [40]])
    states = torch.as_tensor(demos.observations, dtype=torch.float32)[rows]
    actions = torch.as_tensor(demos.actions, dtype=torch.float32)[rows]
    noisy = states + torch.randn(states.shape, generator=generator)
    with torch.no_grad():
        before = filter_candidates._unrolled_loss(
            policy, policy.filter_step, states, actions, noisy
        )
        after = filter_candidates._unrolled_loss(tuned, tuned.filter_step, states, actions, noisy)
    assert after < before
    noisy_obs = demos.observations[:8] + np.random.default_rng(2).normal(0, 1, (8, demos.obs_dim))
    start = torch.full((demos.obs_dim,), filter_candidates.GATE_START)
    untuned = filter_candidates._with_filter_step(policy, filter_candidates._gated(start))
    gate_shift = np.abs(_estimates(variants["gate"], noisy_obs) - _estimates(untuned, noisy_obs))
    assert gate_shift.max() > 0.05  # the fit moved the gate away from where it started


def test_quick_run_writes_a_cell_and_a_report_and_resumes(tmp_path):
    out = tmp_path / "filter_candidates"
    run_module("benchmarks.filter_candidates", "run", "--quick", "--out", str(out))
    (stored,) = load_cells(out / "cells")
    for rows in stored["evaluations"].values():  # the sensor block's first two levels only
        assert [row["level"] for row in rows] == list(BLOCKS["sensor"][:2])
        assert all(row["n_episodes"] == 3 for row in rows)
    report = (tmp_path / "filter_candidates.md").read_text()
    for name in filter_candidates.CANDIDATES:
        assert f"| {name} |" in report
    assert "3 episodes" in report and "- unrolled: one seed, no verdict" in report
    again = run_module("benchmarks.filter_candidates", "run", "--quick", "--out", str(out))
    assert "1 done, 0 to run" in again.stdout
