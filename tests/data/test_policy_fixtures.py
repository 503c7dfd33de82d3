"""Checkpoints written before the trainer refactor (``tests/data/checkpoints``, see its
``make_fixtures.py``) load and act as they did, and the same seeds still train to the same
actions."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_decil import load_policy
from tests.data.checkpoints.make_fixtures import (
    CONFIGURATIONS,
    HERE,
    actions_along,
    fixture_observations,
    trained,
)

EXPECTED = np.load(HERE / "expected.npz")
RETRAINED = {"rtol": 1e-4, "atol": 1e-5}
"""30 steps of float32 training on another BLAS kernel may drift in the last bits; a changed
seed, batch order, noise or loss moves actions by ~1e-1."""


@pytest.mark.parametrize("name", sorted(CONFIGURATIONS))
def test_an_old_checkpoint_acts_as_it_did(name):
    policy = load_policy(HERE / f"{name}.safetensors", device="cpu")
    np.testing.assert_array_equal(actions_along(policy, fixture_observations()), EXPECTED[name])


@pytest.mark.parametrize("name", sorted(CONFIGURATIONS))
def test_the_same_seeds_train_to_the_same_actions(name):
    actions = actions_along(trained(name), fixture_observations())
    np.testing.assert_allclose(actions, EXPECTED[name], **RETRAINED)


def test_the_fixtures_are_not_trivial():
    # actions that vary along the episode (DiffusionPolicy's 30 steps leave its samples at one
    # point, away from the bounds) and between methods, inside the [-2, 3] bounds
    for name in CONFIGURATIONS:
        assert ((EXPECTED[name] > -2) & (EXPECTED[name] < 3)).all(), name
        if name != "DiffusionPolicy":
            assert np.ptp(EXPECTED[name], axis=0).min() > 1e-3, name
    assert not np.allclose(EXPECTED["BC"], EXPECTED["DeCIL"])
    assert not np.allclose(EXPECTED["DeCIL"], EXPECTED["DeCIL-adaptive"])
