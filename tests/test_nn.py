"""Tests of sb3_decil.nn: the paper's skip-sum MLP and the in-policy normalizer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sb3_decil.nn import PAPER_EPS, Normalizer, SkipSumMLP, column_mean_std


# ---------------------------------------------------------------------- SkipSumMLP
@pytest.mark.parametrize(("in_dim", "out_dim", "n_layers"), [(3, 2, 1), (7, 5, 4)])
def test_mlp_output_shape(in_dim, out_dim, n_layers):
    torch.manual_seed(0)
    net = SkipSumMLP(in_dim, out_dim, hidden_dim=16, n_layers=n_layers)
    assert len(net.hidden) == n_layers
    assert all(layer.out_features == 16 for layer in net.hidden)
    out = net(torch.randn(9, in_dim))
    assert out.shape == (9, out_dim)
    assert out.dtype == torch.float32


def test_mlp_sums_hidden_activations_before_tanh():
    torch.manual_seed(1)
    net = SkipSumMLP(4, 3, hidden_dim=8, n_layers=3)
    x = torch.randn(6, 4)
    h, total = x, torch.zeros(6, 8)
    for layer in net.hidden:
        h = torch.relu(layer(h))
        total = total + h
    expected = net.head(torch.tanh(total))
    torch.testing.assert_close(net(x), expected)


@pytest.mark.parametrize(("n_layers", "hidden_dim"), [(0, 8), (2, 0)])
def test_mlp_invalid_sizes(n_layers, hidden_dim):
    with pytest.raises(ValueError, match="need n_layers >= 1 and hidden_dim >= 1"):
        SkipSumMLP(3, 2, hidden_dim=hidden_dim, n_layers=n_layers)


def test_mlp_output_bounded_for_huge_inputs():
    torch.manual_seed(2)
    net = SkipSumMLP(5, 3, hidden_dim=16, n_layers=4)
    # tanh(.) is in [-1, 1], so |out_j| <= sum_k |W_jk| + |b_j|.
    bound = net.head.weight.abs().sum(dim=1) + net.head.bias.abs()
    x = torch.randn(256, 5) * 1e8
    with torch.no_grad():
        out = net(x)
    assert torch.isfinite(out).all()
    assert (out.abs() <= bound + 1e-5).all()
    # Without the tanh the output would grow with the input (~1e8 here).
    assert out.abs().max() < 1e3


# ---------------------------------------------------------------------- Normalizer
def constant_dim_data(seed: int = 0, noise: float = 1e-3) -> np.ndarray:
    """(500, 3): dim 0 varies (std ~2), dim 1 is 3.0 plus tiny noise, dim 2 is exactly 0.5."""
    rng = np.random.default_rng(seed)
    return np.stack(
        [2.0 * rng.normal(size=500) + 1.0, 3.0 + noise * rng.normal(size=500), np.full(500, 0.5)],
        axis=1,
    )


def test_normalizer_starts_as_identity_and_unfitted():
    norm = Normalizer(3)
    assert not bool(norm.fitted)
    x = torch.randn(4, 3)
    torch.testing.assert_close(norm(x), x)
    assert {name for name, _ in norm.named_buffers()} == {"mean", "scale", "fitted"}


def test_standard_mode_uses_std_floor():
    data = constant_dim_data()
    norm = Normalizer(3, mode="standard", std_floor=1e-2)
    norm.fit(data)
    assert bool(norm.fitted)
    std = data.std(axis=0)
    assert std[1] < 1e-2 and std[2] == 0.0  # the premise: two near-constant dims
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(norm.scale.numpy(), [std[0], 1e-2, 1e-2], rtol=1e-6)

    # Noise on a (near) constant dim is amplified at most 1 / std_floor = 100 times.
    x = torch.as_tensor(data[:50], dtype=torch.float32)
    noise = torch.zeros_like(x)
    noise[:, 1:] = 1e-3 * torch.randn(50, 2, generator=torch.Generator().manual_seed(0))
    change = (norm(x + noise) - norm(x)).abs()
    assert (change[:, 1:] <= noise[:, 1:].abs() / 1e-2 * (1 + 1e-3) + 1e-5).all()
    assert change[:, 1:].max() < 1.0  # 1e-3 noise stays well below one normalized unit


def test_standard_mode_keeps_large_std():
    data = constant_dim_data()
    norm = Normalizer(3, mode="standard", std_floor=5.0)  # a floor above every std
    norm.fit(data)
    np.testing.assert_allclose(norm.scale.numpy(), [5.0, 5.0, 5.0])


def test_paper_mode_matches_numpy_exactly():
    data = constant_dim_data()
    norm = Normalizer(3, mode="paper")
    norm.fit(data)
    mu = data.mean(axis=0).astype(np.float32)
    scale = (data.std(axis=0) + 1e-8).astype(np.float32)
    x = data[:100].astype(np.float32)
    expected = (x - mu) / scale  # float32 numpy
    got = norm(torch.as_tensor(x)).numpy()
    np.testing.assert_array_equal(got, expected)
    assert PAPER_EPS == 1e-8
    assert norm.scale[2].item() == pytest.approx(1e-8, rel=1e-6)  # std 0: the scale is just eps


def test_paper_mode_amplifies_noise_on_constant_dim():
    data = constant_dim_data()
    norm = Normalizer(3, mode="paper")
    norm.fit(data)
    x = torch.as_tensor(data[:1], dtype=torch.float32)
    noisy = x.clone()
    noisy[0, 2] += 1e-3  # 0.5 + 1e-3 on the dim that is exactly 0.5 in the demos
    change = (norm(noisy) - norm(x))[0]
    actual_noise = float(noisy[0, 2]) - float(x[0, 2])  # 1e-3 up to float32 rounding
    assert change[2].item() == pytest.approx(actual_noise * 1e8, rel=1e-3)
    assert change[2].item() > 1e4
    assert change[0].item() == 0.0 and change[1].item() == 0.0
    # The standard mode bounds the same perturbation.
    standard = Normalizer(3, mode="standard")
    standard.fit(data)
    assert (standard(noisy) - standard(x))[0, 2].item() == pytest.approx(
        actual_noise * 100, rel=1e-3
    )


def test_none_mode_is_identity():
    data = constant_dim_data()
    norm = Normalizer(3, mode="none")
    norm.fit(data)
    assert bool(norm.fitted)
    x = torch.as_tensor(data[:20], dtype=torch.float32) * 7.0
    assert torch.equal(norm(x), x)
    assert torch.equal(norm.unnormalize(x), x)
    assert torch.equal(norm.mean, torch.zeros(3)) and torch.equal(norm.scale, torch.ones(3))


@pytest.mark.parametrize("mode", ["Standard", "zscore", "", None])
def test_invalid_mode(mode):
    with pytest.raises(ValueError, match="normalization must be one of"):
        Normalizer(3, mode=mode)


@pytest.mark.parametrize("std_floor", [0.0, -1.0, float("nan")])
def test_invalid_std_floor(std_floor):
    with pytest.raises(ValueError, match="std_floor must be > 0"):
        Normalizer(3, std_floor=std_floor)


@pytest.mark.parametrize("mode", ["standard", "paper", "none"])
def test_normalize_unnormalize_round_trip(mode):
    rng = np.random.default_rng(3)
    data = rng.normal(loc=[1.0, -4.0, 10.0], scale=[0.5, 3.0, 0.02], size=(300, 3))
    norm = Normalizer(3, mode=mode)
    norm.fit(data)
    x = torch.as_tensor(data[:50], dtype=torch.float32)
    torch.testing.assert_close(norm.unnormalize(norm(x)), x, rtol=1e-5, atol=1e-5)
    z = torch.randn(10, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(norm(norm.unnormalize(z)), z, rtol=1e-4, atol=1e-4)
    if mode != "none":
        normalized = norm(torch.as_tensor(data, dtype=torch.float32))
        torch.testing.assert_close(normalized.mean(0), torch.zeros(3), rtol=0, atol=1e-4)
        torch.testing.assert_close(
            normalized.std(0, unbiased=False), torch.ones(3), rtol=1e-3, atol=0
        )


def test_normalizer_state_dict_round_trip():
    data = constant_dim_data()
    norm = Normalizer(3, mode="standard")
    norm.fit(data)
    other = Normalizer(3, mode="standard")
    other.load_state_dict(norm.state_dict())
    assert bool(other.fitted)
    assert torch.equal(other.mean, norm.mean) and torch.equal(other.scale, norm.scale)
    assert "mode='standard'" in repr(norm) and "dim=3" in repr(norm)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_column_mean_std_is_numpys_float64_mean_and_std_and_leaves_its_input(dtype):
    rng = np.random.default_rng(3)
    # offsets far larger than the spreads: a one-pass E[x^2] - E[x]^2 would lose the std
    data = rng.normal(size=(5_000, 6)) * [1e-3, 1, 10, 0, 1e-2, 5] + [1e4, -3, 0, 7, 1e3, 0]
    data = data.astype(dtype)
    before = data.copy()
    mean, std = column_mean_std(torch.as_tensor(data))
    assert mean.dtype == std.dtype == torch.float64 and np.array_equal(data, before)
    np.testing.assert_allclose(mean.numpy(), data.astype(np.float64).mean(axis=0), rtol=1e-13)
    np.testing.assert_allclose(
        std.numpy(), data.astype(np.float64).std(axis=0), rtol=1e-9, atol=1e-12
    )
    assert std[3] == 0


def test_fitted_statistics_are_numpys_rounded_to_float32():
    rng = np.random.default_rng(4)
    data = rng.normal(size=(20_000, 8)) * rng.uniform(1e-3, 10, 8) + rng.normal(0, 100, 8)
    data = data.astype(np.float32)
    for mode in ("standard", "paper"):
        normalizer = Normalizer(8, mode)
        normalizer.fit(data)
        std = data.astype(np.float64).std(axis=0)
        scale = np.maximum(std, 1e-2) if mode == "standard" else std + 1e-8
        expected_mean = data.astype(np.float64).mean(axis=0).astype(np.float32)
        assert np.array_equal(normalizer.mean.numpy(), expected_mean)
        assert np.array_equal(normalizer.scale.numpy(), scale.astype(np.float32))
