"""Tests of sb3_decil.spaces: Box spaces as JSON and back, and how spaces are compared."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gymnasium import spaces

from sb3_decil import CheckpointError, SpaceMismatchError
from sb3_decil.spaces import space_from_json, space_to_json, spaces_equal


@pytest.mark.parametrize(
    "space",
    [
        spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32),
        spaces.Box(
            low=np.array([-1.0, -np.inf, 0.0]), high=np.array([np.inf, 2.5, 1e-3]), dtype=np.float64
        ),
        spaces.Box(-1.0, 1.0, shape=(2, 2), dtype=np.float32),
    ],
    ids=["infinite", "mixed_float64", "2d"],
)
def test_space_json_round_trip(space):
    description = space_to_json(space)
    text = json.dumps(description)  # as stored in the checkpoint metadata
    restored = space_from_json(json.loads(text))
    assert isinstance(restored, spaces.Box)
    assert restored.shape == space.shape
    assert restored.dtype == space.dtype
    np.testing.assert_array_equal(restored.low, space.low)
    np.testing.assert_array_equal(restored.high, space.high)
    assert spaces_equal(restored, space)
    # Infinite bounds are stored as floats (JSON Infinity), not clipped to a finite value.
    np.testing.assert_array_equal(np.isinf(description["low"]), np.isinf(space.low).reshape(-1))
    np.testing.assert_array_equal(np.isinf(description["high"]), np.isinf(space.high).reshape(-1))


@pytest.mark.parametrize("space", [spaces.Discrete(3), spaces.Discrete(5, start=-2)])
def test_discrete_space_json_round_trip(space):
    restored = space_from_json(json.loads(json.dumps(space_to_json(space))))
    assert restored == space and spaces_equal(restored, space)
    assert not spaces_equal(restored, spaces.Discrete(space.n + 1, start=space.start))
    assert not spaces_equal(restored, spaces.Box(-1.0, 1.0, (1,), np.float32))


def test_space_json_errors():
    with pytest.raises(SpaceMismatchError, match="only Box and Discrete spaces"):
        space_to_json(spaces.MultiDiscrete([2, 3]))
    with pytest.raises(CheckpointError, match="unsupported space description 'MultiDiscrete'"):
        space_from_json({"type": "MultiDiscrete", "nvec": [2, 3]})
    for n in (0, 2.0, "3", True, 10**9):
        with pytest.raises(CheckpointError, match="Discrete space needs n"):
            space_from_json({"type": "Discrete", "n": n})
    with pytest.raises(CheckpointError, match="start must be an int"):
        space_from_json({"type": "Discrete", "n": 2, "start": 0.5})


def test_spaces_equal_ignores_float_width_only():
    a = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    assert spaces_equal(a, spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64))
    assert not spaces_equal(a, spaces.Box(-1.0, 2.0, shape=(2,), dtype=np.float32))
    assert not spaces_equal(a, spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32))
    assert not spaces_equal(a, spaces.Discrete(2))
