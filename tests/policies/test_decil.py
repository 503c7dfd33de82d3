"""DeCIL-specific behaviour: the denoiser contracts, variants, noise scales, arguments."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sb3_decil import DeCIL
from tests.helpers import INTERSECTION_EPOCHS, INTERSECTION_NETWORK, TINY, box_space


@pytest.fixture(scope="module")
def held_out_decil(intersection_env, intersection_demos):
    """DeCIL (the authors' Intersection networks) trained on 8 episodes; the other 2 are held
    out."""
    train, val = intersection_demos.split(val_episodes=2)
    spaces = (intersection_env.observation_space, intersection_env.action_space)
    policy = DeCIL(*spaces, seed=0, **INTERSECTION_NETWORK)
    policy.learn_from_demos(train, n_epochs=INTERSECTION_EPOCHS)
    return policy, val


@pytest.mark.slow
def test_denoiser_beats_its_inputs_and_an_input_blind_denoiser_on_held_out_episodes(
    held_out_decil,
):
    policy, val = held_out_decil
    rng = np.random.default_rng(0)
    # The training noise (noise_std in normalized units) converted to raw units.
    raw_std = policy.target_noise_std.cpu().numpy() * policy.obs_normalizer.scale.cpu().numpy()
    clean = val.next_observations
    noisy = (clean + rng.normal(size=clean.shape) * raw_std).astype(np.float32)
    _, denoised = policy.denoise(val.observations, noisy)
    # What d gives when its noisy input carries no information (replaced by x_t).
    _, blind = policy.denoise(val.observations, val.observations)

    def mse(estimate):
        return float(np.mean((estimate - clean) ** 2))

    scores = {
        "denoised": mse(denoised),
        "noisy input": mse(noisy),
        "x_t": mse(val.observations),
        "input-blind": mse(blind),
    }
    assert scores["denoised"] < min(v for k, v in scores.items() if k != "denoised"), scores
    # denoise() feeds its next_observations to d (not, e.g., f's prediction).
    _, shifted = policy.denoise(val.observations, noisy + 1.0)
    assert np.abs(shifted - denoised).mean() > 1e-3


@pytest.mark.parametrize("variant", ["state_only", "joint"])
@pytest.mark.parametrize("residual", ["state", "next_state", "none"])
def test_residual_adds_the_correction_to_what_it_names(variant, residual):
    # joint: d's input y is [a_t, x_{t+1}], so the next-state base is y's last obs_dim entries
    policy = DeCIL(box_space(4), box_space(2), variant=variant, residual=residual, seed=0, **TINY)
    obs = torch.randn(5, 4)
    corrupted = torch.randn(5, 4 + (2 if variant == "joint" else 0))
    with torch.no_grad():
        raw = policy.denoiser(torch.cat([obs, corrupted], dim=1))
        denoised = policy._denoise(obs, corrupted)
    base = {"state": obs, "next_state": corrupted[:, -4:], "none": torch.zeros_like(obs)}
    torch.testing.assert_close(denoised[:, 2:], raw[:, 2:] + base[residual])
    torch.testing.assert_close(denoised[:, :2], raw[:, :2])


def test_a_noise_range_draws_log_uniform_scales():
    # noise_std_max: each row's next-state noise is sigma * spread, sigma log-uniform in
    # [noise_std, noise_std_max], i.e. a factor in [1, max / std] on target_noise_std
    policy = DeCIL(box_space(4), box_space(2), noise_std=0.1, noise_std_max=0.4, **TINY)
    scale = policy._noise_scale(20_000, torch.Generator().manual_seed(0), torch.device("cpu"))
    assert scale.shape == (20_000, 1)
    assert float(scale.min()) >= 1.0 and float(scale.max()) <= 4.0
    exponent = torch.log(scale) / np.log(4.0)  # uniform on [0, 1]
    assert float(exponent.mean()) == pytest.approx(0.5, abs=0.01)
    assert float((exponent < 0.25).float().mean()) == pytest.approx(0.25, abs=0.01)
    fixed = DeCIL(box_space(4), box_space(2), noise_std=0.1, **TINY)
    ones = fixed._noise_scale(5, torch.Generator().manual_seed(0), torch.device("cpu"))
    assert torch.equal(ones, torch.ones(5, 1))


def test_legacy_boolean_residual_reads_as_its_named_mode():
    spaces = (box_space(4), box_space(2))
    assert DeCIL(*spaces, residual=True, **TINY).residual == "next_state"
    assert DeCIL(*spaces, residual=False, **TINY).residual == "none"
    assert DeCIL(*spaces, **TINY).residual == "state"


def test_noise_std_is_sigma_times_normalized_spread(intersection_env, intersection_demos):
    policy = DeCIL(
        intersection_env.observation_space, intersection_env.action_space, noise_std=0.2, seed=0
    )
    policy.learn_from_demos(intersection_demos, n_epochs=1)
    normalized = (intersection_demos.next_observations - policy.obs_normalizer.mean.numpy()) / (
        policy.obs_normalizer.scale.numpy()
    )
    np.testing.assert_allclose(
        policy.target_noise_std.numpy(), 0.2 * normalized.std(axis=0), rtol=1e-4
    )


def test_joint_variant_shapes_and_action_noise(intersection_env, intersection_demos):
    policy = DeCIL(
        intersection_env.observation_space,
        intersection_env.action_space,
        variant="joint",
        noise_std=0.1,
        action_noise_std=0.3,
        hidden_dim=16,
        n_layers=2,
        seed=0,
    )
    assert policy.dynamics.head.out_features == 2 + 4
    assert policy.denoiser.hidden[0].in_features == 4 + 2 + 4
    assert policy.denoiser.head.out_features == 2 + 4
    policy.learn_from_demos(intersection_demos, n_epochs=1)
    noise = policy.target_noise_std.numpy()
    act_spread = policy.action_normalizer(torch.as_tensor(intersection_demos.actions)).std(
        0, unbiased=False
    )
    np.testing.assert_allclose(noise[:2], 0.3 * act_spread.numpy(), rtol=1e-4)
    next_spread = policy.obs_normalizer(torch.as_tensor(intersection_demos.next_observations))
    np.testing.assert_allclose(
        noise[2:], 0.1 * next_spread.std(0, unbiased=False).numpy(), rtol=1e-4
    )
    assert policy.predict(np.zeros(4, dtype=np.float32))[0].shape == (2,)
    # the joint denoiser takes a candidate action (default: f's) beside the next state
    obs, next_obs = intersection_demos.observations[:5], intersection_demos.next_observations[:5]
    f_actions = (
        policy.action_normalizer.unnormalize(
            policy.dynamics(policy.obs_normalizer(torch.as_tensor(obs)))[:, :2]
        )
        .detach()
        .numpy()
    )
    np.testing.assert_allclose(
        policy.denoise(obs, next_obs, f_actions)[0], policy.denoise(obs, next_obs)[0], atol=1e-5
    )
    assert (
        np.abs(
            policy.denoise(obs, next_obs, f_actions + 1.0)[0] - policy.denoise(obs, next_obs)[0]
        ).max()
        > 1e-4
    )
    with pytest.raises(ValueError, match=r"actions must have shape \(5, 2\), got \(5, 3\)"):
        policy.denoise(obs, next_obs, np.zeros((5, 3)))
    with pytest.raises(ValueError, match="actions must be finite"):
        policy.denoise(obs, next_obs, np.full((5, 2), np.nan))
    plain = DeCIL(intersection_env.observation_space, intersection_env.action_space, **TINY)
    with pytest.raises(ValueError, match="joint variant only"):
        plain.denoise(obs, next_obs, f_actions)


def test_state_only_variant_shapes(intersection_env):
    policy = DeCIL(
        intersection_env.observation_space, intersection_env.action_space, hidden_dim=16, n_layers=2
    )
    assert policy.dynamics.head.out_features == 4
    assert policy.denoiser.hidden[0].in_features == 4 + 4
    assert policy.denoiser.head.out_features == 2 + 4


def test_zero_noise_gives_zero_noise_scale(intersection_env, intersection_demos):
    policy = DeCIL(
        intersection_env.observation_space,
        intersection_env.action_space,
        noise_std=0.0,
        hidden_dim=16,
        n_layers=2,
    )
    policy.learn_from_demos(intersection_demos, n_epochs=1)
    assert torch.count_nonzero(policy.target_noise_std) == 0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"variant": "residual"}, "variant must be one of"),
        ({"noise_std": -0.1}, "must be >= 0"),
        ({"action_noise_std": -1.0}, "must be >= 0"),
        ({"action_loss_weight": 1.5}, r"action_loss_weight must be in \[0, 1\]"),
        ({"normalization": "minmax"}, "normalization must be one of"),
        ({"noise_std": 0.2, "noise_std_max": 0.1}, "0 < noise_std <= noise_std_max"),
        ({"noise_std": 0.0, "noise_std_max": 0.1}, "0 < noise_std <= noise_std_max"),
    ],
)
def test_bad_arguments_raise(intersection_env, kwargs, message):
    with pytest.raises(ValueError, match=message):
        DeCIL(intersection_env.observation_space, intersection_env.action_space, **kwargs)


def test_paper_normalization_round_trips(intersection_env, intersection_demos, tmp_path):
    policy = DeCIL(
        intersection_env.observation_space,
        intersection_env.action_space,
        normalization="paper",
        variant="joint",
        hidden_dim=16,
        n_layers=2,
        seed=1,
    )
    policy.learn_from_demos(intersection_demos, n_epochs=2)
    std = intersection_demos.states().astype(np.float64).std(axis=0)
    np.testing.assert_allclose(policy.obs_normalizer.scale.numpy(), (std + 1e-8).astype(np.float32))
    policy.save(tmp_path / "p.safetensors")
    loaded = DeCIL.load(tmp_path / "p.safetensors")
    assert loaded.normalization == "paper" and loaded.variant == "joint"
    obs = intersection_demos.observations[:32]
    np.testing.assert_array_equal(loaded.predict(obs)[0], policy.predict(obs)[0])


def test_robust_adds_the_recommended_settings_and_overrides_win(tmp_path):
    from sb3_decil.errors import HyperparameterError
    from sb3_decil.policies.decil import ROBUST_SETTINGS

    obs_space, act_space = box_space(4), box_space(2)
    robust = DeCIL.robust(obs_space, act_space, seed=0)
    default = DeCIL(obs_space, act_space, seed=0)
    assert ROBUST_SETTINGS  # differs from the defaults in at least one setting
    for name, value in ROBUST_SETTINGS.items():
        assert getattr(robust.hyperparameters, name) == value != getattr(default, name)
    others = {n: v for n, v in vars(default.hyperparameters).items() if n not in ROBUST_SETTINGS}
    assert others == {n: getattr(robust.hyperparameters, n) for n in others}
    mine = DeCIL.robust(obs_space, act_space, inference="one_step", hidden_dim=32, device="cpu")
    assert (mine.inference, mine.hidden_dim, mine.device.type) == ("one_step", 32, "cpu")
    with pytest.raises(HyperparameterError, match="hiden_dim"):
        DeCIL.robust(obs_space, act_space, hiden_dim=32)
