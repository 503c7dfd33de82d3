"""NoisyBC over a range of noise levels (``noise_std_max``, ``clean_fraction``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sb3_decil import HyperparameterError, NoisyBC, load_policy
from sb3_decil.checkpoint import read_checkpoint, write_checkpoint
from sb3_decil.data.noise import row_noise_std
from tests.helpers import TINY, box_space, random_batch


class _NoisyBCAsBefore(NoisyBC):
    """NoisyBC's input noise as it was before the range settings existed."""

    def _noisy(self, obs, generator):
        noise = torch.randn(obs.shape, generator=generator, device=obs.device, dtype=obs.dtype)
        return obs + self.noise_std * noise


def test_the_default_settings_train_bit_for_bit_as_before(intersection_env, intersection_demos):
    spaces_ = (intersection_env.observation_space, intersection_env.action_space)
    ours, before = (cls(*spaces_, seed=0, **TINY) for cls in (NoisyBC, _NoisyBCAsBefore))
    for policy in (ours, before):
        policy.learn_from_demos(intersection_demos, n_epochs=3, batch_size=64)
    for name, tensor in ours.state_dict().items():
        assert torch.equal(tensor, before.state_dict()[name]), name


def test_a_checkpoint_without_the_range_settings_loads_unchanged(
    intersection_env, intersection_demos, tmp_path
):
    policy = NoisyBC(intersection_env.observation_space, intersection_env.action_space, **TINY)
    policy.learn_from_demos(intersection_demos, n_epochs=2, batch_size=64)
    policy.save(tmp_path / "new.safetensors")
    tensors, header = read_checkpoint(tmp_path / "new.safetensors")
    for name in ("noise_std_max", "clean_fraction"):
        del header["kwargs"][name]  # what a checkpoint of an earlier version holds
    write_checkpoint(tmp_path / "old.safetensors", tensors, header, ())
    loaded = load_policy(tmp_path / "old.safetensors")
    assert loaded.hyperparameters == policy.hyperparameters
    assert (loaded.noise_std_max, loaded.clean_fraction) == (None, 0.0)
    observations = np.random.default_rng(0).uniform(-10, 10, (64, 4)).astype(np.float32)
    np.testing.assert_array_equal(loaded.predict(observations)[0], policy.predict(observations)[0])


def test_each_row_draws_a_log_uniform_std_or_none():
    policy = NoisyBC(
        box_space(4), box_space(2), noise_std=0.1, noise_std_max=4.0, clean_fraction=0.2, **TINY
    )
    n = 40_000
    obs = torch.zeros(n, 4)
    std = row_noise_std(policy.hyperparameters, obs, (n, 1), torch.Generator().manual_seed(0))
    assert std.shape == (n, 1)
    std = std[:, 0].numpy()
    clean = std == 0
    assert abs(clean.mean() - 0.2) < 4 * math.sqrt(0.2 * 0.8 / n)
    noisy = std[~clean]
    assert noisy.min() >= 0.1 * (1 - 1e-6) and noisy.max() <= 4.0 * (1 + 1e-6)
    # log-uniform: log(std / 0.1) / log(40) is uniform on [0, 1]
    u = np.sort(np.log(noisy / 0.1) / np.log(40.0))
    grid = np.arange(1, len(u) + 1) / len(u)
    assert np.abs(u - grid).max() < 1.63 / math.sqrt(len(u))  # Kolmogorov-Smirnov at 1%


def test_the_noise_of_a_row_has_its_drawn_std():
    policy = NoisyBC(
        box_space(2_000), box_space(1), noise_std=0.5, noise_std_max=2.0, clean_fraction=0.3,
        **TINY,
    )  # fmt: skip
    obs = torch.zeros(400, 2_000)
    noisy = policy._noisy(obs, torch.Generator().manual_seed(1))
    generator = torch.Generator().manual_seed(1)
    torch.randn(obs.shape, generator=generator)  # the noise comes first, then each row's std
    std = row_noise_std(policy.hyperparameters, obs, (400, 1), generator)[:, 0]
    np.testing.assert_allclose(noisy.std(dim=1).numpy(), std.numpy(), rtol=0.1, atol=1e-7)
    assert ((noisy == 0).all(dim=1) == (std == 0)).all()


def test_the_draws_follow_the_batch_shape_and_the_generator_only():
    policy = NoisyBC(
        box_space(4), box_space(2), noise_std=0.1, noise_std_max=4.0, clean_fraction=0.2,
        seed=0, **TINY,
    )  # fmt: skip
    batch = random_batch()
    first = policy.compute_loss(batch, torch.Generator().manual_seed(3))[0]
    torch.manual_seed(99)  # the global generator plays no part
    assert torch.equal(first, policy.compute_loss(batch, torch.Generator().manual_seed(3))[0])
    assert not torch.equal(first, policy.compute_loss(batch, torch.Generator().manual_seed(4))[0])
    stacked = torch.zeros(3, 5, 4)  # e.g. K runs' rows: one std per row of every run
    noisy = policy._noisy(stacked, torch.Generator().manual_seed(0))
    assert noisy.shape == (3, 5, 4)


@pytest.mark.parametrize(
    ("settings", "named"),
    [
        ({"noise_std": 0.5, "noise_std_max": 0.2}, "noise_std_max"),
        ({"noise_std": 0.0, "noise_std_max": 1.0}, "noise_std_max"),
        ({"noise_std_max": -1.0}, "noise_std_max"),
        ({"clean_fraction": 1.5}, "clean_fraction"),
        ({"clean_fraction": -0.1}, "clean_fraction"),
        ({"clean_fraction": "some"}, "clean_fraction"),
    ],
)
def test_bad_range_settings_are_named(settings, named):
    with pytest.raises(HyperparameterError, match=named):
        NoisyBC(box_space(4), box_space(2), **settings)
