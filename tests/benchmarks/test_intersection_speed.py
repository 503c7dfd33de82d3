"""The vectorized demonstrator rollout that ``benchmarks.intersection_speed`` times against the
original-style loop: same shapes, and the same trajectory from the same generator."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.intersection_speed import rollout_demonstrators
from benchmarks.reference.intersection import reference_rollout_demonstrators


@pytest.mark.parametrize("human_model", ["boltzmann", "self_centered"])
def test_rollout_demonstrators_consistent(human_model):
    rng = np.random.default_rng(0)
    x0 = np.c_[rng.uniform(-10, 0, 5), rng.uniform(-10, 10, 5)]
    y0 = np.c_[rng.uniform(-10, 10, 5), rng.uniform(-10, 0, 5)]
    for fn in (rollout_demonstrators, reference_rollout_demonstrators):
        states, robot, human = fn(x0, y0, np.random.default_rng(1), human=human_model)
        assert (
            states.shape == (5, 21, 4) and robot.shape == (5, 20, 2) and human.shape == (5, 20, 2)
        )
        np.testing.assert_allclose(states[:, 1:, :2] - states[:, :-1, :2], robot, atol=1e-12)
        np.testing.assert_allclose(states[:, 1:, 2:] - states[:, :-1, 2:], human, atol=1e-12)
        np.testing.assert_array_equal(states[:, 0, :2], x0)
    # one episode: both consume the generator identically -> same trajectory
    a = rollout_demonstrators(x0[:1], y0[:1], np.random.default_rng(3), human=human_model)
    b = reference_rollout_demonstrators(x0[:1], y0[:1], np.random.default_rng(3), human=human_model)
    for arr_a, arr_b in zip(a, b, strict=True):
        np.testing.assert_allclose(arr_a, arr_b, atol=1e-9)
