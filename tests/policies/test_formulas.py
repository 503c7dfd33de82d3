"""The documented formulas, pinned against independent re-computations on random inputs (not
only through their effect on a toy task), and every inference path's actions in env units."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from sb3_decil import BC, DeCIL, Demos, DiffusionPolicy, JointBC, NoisyBC, RecurrentBC, StableBC
from sb3_decil.policies.decil import NOISE_MEMORY
from tests.helpers import TINY, box_space

OBS = 3


def _numpy_adaptive_step(memory, obs, denoised):
    """``DeCIL.adaptive_filter_step`` as its docstring writes it, in float64 NumPy."""
    estimate, previous, before, noise_var, mismatch_var, steps = (
        np.asarray(m, np.float64) for m in memory
    )
    steps = steps + 1
    rate = np.maximum(1.0 / steps, 1.0 / NOISE_MEMORY)[:, None]
    mismatch_var = mismatch_var + rate * ((denoised - obs) ** 2 - mismatch_var)
    curvature_rate = np.where(
        steps >= 2, np.maximum(1.0 / np.maximum(steps - 1, 1), 1.0 / NOISE_MEMORY), 0.0
    )[:, None]
    second_difference = obs - 2 * previous + before  # variance 6 R for i.i.d. noise of variance R
    noise_var = noise_var + curvature_rate * (second_difference**2 / 6 - noise_var)
    gain = np.minimum(noise_var / np.maximum(mismatch_var, 1e-12), 1.0)
    return obs + gain * (denoised - obs), obs, previous, noise_var, mismatch_var, steps


def test_the_adaptive_gain_is_the_documented_formula_term_by_term():
    policy = DeCIL(box_space(OBS), box_space(2), seed=0, **TINY)
    rng = np.random.default_rng(0)
    n = 5
    observations = rng.normal(size=(70, n, OBS)).astype(np.float32)
    ours = (observations[0],) * 3 + (np.zeros((n, OBS)), np.zeros((n, OBS)), np.zeros(n))
    ours = tuple(torch.as_tensor(np.asarray(m, np.float32)) for m in ours)
    reference = tuple(m.numpy().astype(np.float64) for m in ours)
    gains_seen = []
    with torch.no_grad():
        for t in range(1, 70):  # steps 1 and 2 (no second difference yet), and past 1/50
            obs = torch.as_tensor(observations[t])
            denoised = policy.filter_step(ours[0], obs).numpy().astype(np.float64)
            reference = _numpy_adaptive_step(reference, observations[t], denoised)
            ours = policy.adaptive_filter_step(ours, obs)
            for mine, theirs in zip(ours, reference, strict=True):
                np.testing.assert_allclose(mine.numpy(), theirs, rtol=2e-4, atol=1e-5)
            gains_seen.append(reference[3] / np.maximum(reference[4], 1e-12))
    gains = np.concatenate([g.ravel() for g in gains_seen])
    assert (gains > 1).any() and ((gains > 0.05) & (gains < 0.95)).any()  # clamp and interior


@pytest.mark.parametrize("residual", ["next_state", "state", "none"])
def test_the_residual_adds_to_what_it_names_on_random_tensors(residual):
    policy = DeCIL(box_space(OBS), box_space(2), seed=0, residual=residual, **TINY)
    g = torch.Generator().manual_seed(1)
    out, obs, corrupted = (torch.randn(7, n, generator=g) for n in (2 + OBS, OBS, OBS))
    base = {"next_state": corrupted, "state": obs, "none": torch.zeros_like(obs)}[residual]
    expected = torch.cat([out[:, :2], out[:, 2:] + base], dim=1)
    torch.testing.assert_close(policy.add_residual(out, obs, corrupted), expected)


def test_noisy_bcs_loss_is_mse_on_inputs_plus_noise_std_times_the_generators_normals():
    policy = NoisyBC(box_space(OBS), box_space(2), seed=0, noise_std=0.7, **TINY)
    g = torch.Generator().manual_seed(3)
    obs, act = torch.randn(16, OBS, generator=g), torch.randn(16, 2, generator=g)
    from sb3_decil.data import TransitionBatch

    batch = TransitionBatch(obs, act, obs)
    loss, _ = policy.compute_loss(batch, torch.Generator().manual_seed(9))
    noise = torch.randn(obs.shape, generator=torch.Generator().manual_seed(9))
    expected = torch.mean((policy.actor(obs + 0.7 * noise) - act) ** 2)
    torch.testing.assert_close(loss, expected)


def test_standard_normalization_divides_by_the_std_floored_in_raw_units():
    rng = np.random.default_rng(4)
    data = rng.normal(size=(50, 4)) * np.array([5.0, 1e-4, 0.0, 2.0]) + np.array([1, 2, 3, 4])
    policy = BC(box_space(4), box_space(1), seed=0, std_floor=0.05, **TINY)
    demos = Demos.from_arrays(data, data[:, :1], data, np.zeros(50, int))
    policy.fit_normalizers(demos)
    x = rng.normal(size=(6, 4))
    states = demos.states()  # the observations and each episode's last next observation
    expected = (x - states.mean(0)) / np.maximum(states.std(0), 0.05)
    got = policy.obs_normalizer(torch.as_tensor(x, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------ units
LOW, HIGH = 100.0, 300.0
UNITS_CASES = {
    "BC": (BC, {}),
    "NoisyBC": (NoisyBC, {}),
    "JointBC": (JointBC, {}),
    # the stability penalty pulls against this fast-changing expert: the loss is what is tested
    "StableBC": (StableBC, {"controlled_dims": [0, 1], "eigen_weight": 0.1}),
    "DiffusionPolicy": (DiffusionPolicy, {"n_diffusion_steps": 20, "n_inference_steps": 5}),
    "DeCIL": (DeCIL, {}),
    "DeCIL-joint": (DeCIL, {"variant": "joint"}),
    "DeCIL-filter": (DeCIL, {"inference": "filter"}),
    "DeCIL-adaptive": (DeCIL, {"inference": "adaptive_filter"}),
    "RecurrentBC": (RecurrentBC, {"window": 4, "recurrent_dim": 16}),
}


@pytest.fixture(scope="module")
def far_units_demos():
    """Observations around 1000 with spreads of 50 and 0.01, actions in [100, 300]: a path
    that skips a normalization or un-normalization lands far away (at a bound)."""
    rng = np.random.default_rng(5)
    episodes = []
    t = np.arange(41)[:, None]
    for _ in range(8):
        phase = rng.uniform(0, 2 * np.pi, size=2)
        x = [1000.0, -3.0] + [50.0, 0.01] * np.sin(t / [6.0, 9.0] + phase)
        action = 200.0 + 60.0 * np.sin(t[:-1] / [6.0, 9.0] + phase + 0.3)
        episodes.append(
            {"observations": x.astype(np.float32), "actions": action.astype(np.float32)}
        )
    return Demos.from_episodes(episodes)


@pytest.mark.parametrize("name", sorted(UNITS_CASES))
def test_every_inference_path_returns_actions_in_the_envs_units(name, far_units_demos):
    cls, extra = UNITS_CASES[name]
    act_space = spaces.Box(LOW, HIGH, (2,), np.float32)
    policy = cls(box_space(2), act_space, seed=0, hidden_dim=32, n_layers=2, **extra)
    policy.learn_from_demos(far_units_demos, gradient_steps=1500, batch_size=64)
    demos = far_units_demos
    first = demos.episode_index == 0
    state, actions = None, []
    for t, obs in enumerate(demos.observations[first]):
        action, state = policy.predict(obs, state, np.array([t == 0]), deterministic=True)
        actions.append(action)
    actions = np.array(actions)
    expert = demos.actions[first]
    error = np.abs(actions - expert).mean()
    constant = np.abs(expert.mean(0) - expert).mean()  # the best action-blind constant
    assert ((actions >= LOW) & (actions <= HIGH)).all()
    assert error < max(0.8 * constant, 5.0), (error, constant)
