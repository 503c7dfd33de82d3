"""The trimmed inference and set-up paths (issue 37) compute what the earlier formulas did:
DeCIL's filter step and adaptive filter step to the bit against the float32 torch expressions
they replaced, predict with no episode start against predict with all-False starts, the
policy's ``device`` against SB3's walk over the parameters, and DeCIL's noise scales within
1e-6 of torch's ``Tensor.std``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3.common.policies import BasePolicy

from sb3_decil import BC, DeCIL, Demos, RecurrentBC
from sb3_decil.policies.decil import NOISE_MEMORY
from tests.helpers import TINY, box_space

OBS, ACT = 5, 2
VARIANTS = [("state_only", "state"), ("state_only", "next_state"), ("state_only", "none"),
            ("joint", "state"), ("joint", "next_state")]  # fmt: skip


def _previous_filter_step(policy: DeCIL, estimate: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """``filter_step`` as it was: d's whole output with the residual, then its state block."""
    corrupted = obs
    if policy.variant == "joint":
        corrupted = torch.cat([policy.dynamics(estimate)[:, :ACT], obs], dim=1)
    return policy._denoise(estimate, corrupted)[:, ACT:]


def _previous_adaptive_step(policy: DeCIL, memory: tuple, obs: torch.Tensor) -> tuple:
    """``adaptive_filter_step`` as it was written before its ops were cut."""
    estimate, previous, before, noise_var, mismatch_var, steps = memory
    steps = steps + 1
    denoised = _previous_filter_step(policy, estimate, obs)
    rate = torch.clamp(1.0 / steps, min=1.0 / NOISE_MEMORY)[:, None]
    mismatch_var = mismatch_var + rate * ((denoised - obs) ** 2 - mismatch_var)
    curvature_rate = torch.where(
        steps >= 2, torch.clamp(1.0 / (steps - 1), min=1.0 / NOISE_MEMORY), 0.0
    )[:, None]
    curvature = obs - 2 * previous + before
    noise_var = noise_var + curvature_rate * (curvature**2 / 6 - noise_var)
    gain = torch.clamp(noise_var / mismatch_var.clamp(min=1e-12), max=1.0)
    return obs + gain * (denoised - obs), obs, previous, noise_var, mismatch_var, steps


@pytest.mark.parametrize(("variant", "residual"), VARIANTS)
def test_the_filter_steps_equal_the_previous_formulas_bit_for_bit(variant, residual):
    policy = DeCIL(
        box_space(OBS), box_space(ACT), variant=variant, residual=residual, seed=0, **TINY
    )
    g = torch.Generator().manual_seed(0)
    n = 16
    observations = 2 * torch.randn(80, n, OBS, generator=g)  # past NOISE_MEMORY steps
    zeros = torch.zeros(n, OBS)
    ours = theirs = (observations[0],) * 3 + (zeros, zeros, zeros[:, 0])
    with torch.no_grad():
        for obs in observations[1:]:
            assert torch.equal(
                policy.filter_step(ours[0], obs), _previous_filter_step(policy, ours[0], obs)
            )
            ours = policy.adaptive_filter_step(ours, obs)
            theirs = _previous_adaptive_step(policy, theirs, obs)
            for mine, previous in zip(ours, theirs, strict=True):
                assert torch.equal(mine, previous)
    assert (ours[3] > 0).all() and (ours[4] > 0).all()  # both statistics were updated


@pytest.mark.parametrize("inference", ["filter", "adaptive_filter"])
def test_no_episode_start_equals_all_false_starts_and_a_start_restarts_its_row(inference):
    policy = DeCIL(box_space(OBS), box_space(ACT), inference=inference, seed=0, **TINY)
    rng = np.random.default_rng(1)
    episode = rng.normal(size=(12, 3, OBS)).astype(np.float32)
    quiet = loud = None
    for obs in episode:
        a_quiet, quiet = policy.predict(obs, state=quiet, deterministic=True)
        a_loud, loud = policy.predict(
            obs, state=loud, episode_start=np.zeros(3), deterministic=True
        )
        assert np.array_equal(a_quiet, a_loud)
        for mine, theirs in zip(quiet, loud, strict=True):
            assert np.array_equal(mine, theirs)
    restarted, state = policy.predict(episode[0], state=quiet, episode_start=[False, True, False])
    fresh, fresh_state = policy.predict(episode[0])
    assert np.array_equal(restarted[1], fresh[1]) and not np.array_equal(restarted[0], fresh[0])
    for mine, theirs in zip(state, fresh_state, strict=True):
        assert np.array_equal(mine[1], theirs[1])


def test_recurrent_bc_without_episode_starts_equals_all_false_starts():
    policy = RecurrentBC(box_space(OBS), box_space(ACT), window=3, seed=0, **TINY)
    rng = np.random.default_rng(2)
    quiet = loud = None
    for obs in rng.normal(size=(6, 2, OBS)).astype(np.float32):
        a_quiet, quiet = policy.predict(obs, state=quiet)
        a_loud, loud = policy.predict(obs, state=loud, episode_start=[0, 0])
        assert np.array_equal(a_quiet, a_loud) and np.array_equal(quiet[0], loud[0])


def test_the_device_is_the_one_sb3_finds_by_walking_the_parameters():
    policy = BC(box_space(OBS), box_space(ACT), device="cpu", **TINY)
    assert policy.device == BasePolicy.device.fget(policy) == torch.device("cpu")
    with torch.device("meta"):
        skeleton = BC(box_space(OBS), box_space(ACT), device="meta", **TINY)
    assert skeleton.device == BasePolicy.device.fget(skeleton) == torch.device("meta")


@pytest.mark.parametrize("variant", ["state_only", "joint"])
def test_decils_noise_scales_are_what_torchs_std_gave(variant):
    rng = np.random.default_rng(5)
    obs = (rng.normal(size=(3_001, OBS)) * [1e-3, 1, 10, 3, 0.1] + 50).astype(np.float32)
    demos = Demos.from_arrays(
        obs[:-1], rng.uniform(-1, 1, (3_000, ACT)).astype(np.float32), obs[1:]
    )
    policy = DeCIL(box_space(OBS), box_space(ACT), variant=variant, noise_std=0.3,
                   action_noise_std=0.1, seed=0, **TINY)  # fmt: skip
    policy.learn_from_demos(demos, gradient_steps=1)
    batch = policy.to_batch(demos)
    target = policy._target(batch)
    sigma = torch.full((target.shape[1],), 0.3)
    if variant == "joint":
        sigma[:ACT] = 0.1
    expected = sigma * target.std(dim=0, unbiased=False)
    torch.testing.assert_close(policy.target_noise_std, expected, rtol=1e-6, atol=0)
    torch.testing.assert_close(
        policy.state_spread, batch.obs.std(dim=0, unbiased=False), rtol=1e-6, atol=0
    )
