"""DART and MOReL checkpoints written before they became algorithm objects load and act as
they did (the files and their expected outputs: ``tests/data/checkpoints``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from sb3_decil import BC, DeCIL, load_policy
from sb3_decil.algorithms import DART, MOReL

FOLDER = Path(__file__).resolve().parents[1] / "data" / "checkpoints"


@pytest.mark.parametrize(
    ("name", "cls", "learner"),
    [("dart_bc", DART, BC), ("dart_decil", DART, DeCIL), ("morel", MOReL, None)],
)
def test_an_old_checkpoint_loads_and_acts_as_it_did(name, cls, learner, tmp_path):
    expected = np.load(FOLDER / f"{name}.npz")
    policy = load_policy(FOLDER / f"{name}.safetensors")
    assert type(policy) is cls
    obs = expected["observations"]
    actions = policy.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(actions, expected["actions"])
    if cls is DART:
        assert type(policy.learner) is learner
        np.testing.assert_array_equal(policy.noise_covariance.numpy(), expected["noise_covariance"])
    else:
        assert policy.usad_threshold == float(expected["threshold"])
        np.testing.assert_array_equal(policy.disagreement(obs, actions), expected["disagreement"])
        np.testing.assert_array_equal(policy.predict_reward(obs, actions), expected["reward"])
    # saved again, the file holds the same tensors under the same names
    policy.save(tmp_path / "again.safetensors")
    old, new = load_file(FOLDER / f"{name}.safetensors"), load_file(tmp_path / "again.safetensors")
    assert old.keys() == new.keys()
    for key, tensor in old.items():
        assert torch.equal(tensor, new[key]), key
