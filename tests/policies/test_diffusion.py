"""DiffusionPolicy-specific behaviour: schedule, timestep conditioning, sampling, multimodality."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from sb3_decil import BC, Demos, DiffusionPolicy, load_policy
from sb3_decil.data import TransitionBatch
from sb3_decil.policies.diffusion import cosine_alpha_bar


def _tiny(env, **kwargs):
    return DiffusionPolicy(
        env.observation_space, env.action_space, hidden_dim=32, n_layers=2, seed=0, **kwargs
    )


@pytest.fixture(scope="module")
def tiny_trained(intersection_env, intersection_demos):
    policy = _tiny(intersection_env)
    policy.learn_from_demos(intersection_demos, n_epochs=20, batch_size=64)
    return policy


def test_cosine_schedule_reaches_pure_noise():
    alpha_bar = cosine_alpha_bar(100)
    assert alpha_bar.shape == (100,)
    # betas capped at 0.999: the last step keeps 1e-3 of an abar of ~2.4e-4 (0.99 gives 2.4e-6)
    assert alpha_bar[0] > 0.99 and alpha_bar[-1] < 1e-6
    assert torch.all(alpha_bar[1:] < alpha_bar[:-1])


def test_policy_schedule_and_ddim_timesteps(intersection_env):
    policy = _tiny(intersection_env, n_diffusion_steps=100, n_inference_steps=10)
    assert float(policy.alpha_bar[-1]) < 1e-2
    # Sampling starts where the forward process ends (spec B7), then descends to t = 9.
    assert policy._inference_timesteps == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    single = _tiny(intersection_env, n_diffusion_steps=20, n_inference_steps=1)
    assert single._inference_timesteps == [19]


def test_timestep_embedding_is_used(intersection_env):
    policy = _tiny(intersection_env)
    noisy, obs = torch.randn(8, 2), torch.randn(8, 4)
    with torch.no_grad():
        early = policy.predict_noise(noisy, obs, torch.zeros(8, dtype=torch.long))
        late = policy.predict_noise(noisy, obs, torch.full((8,), 60, dtype=torch.long))
    assert not torch.allclose(early, late)
    # ...and the embedding MLP is trained (spec B6: the authors' t_emb never reached the net).
    batch = TransitionBatch(obs=obs, act=torch.randn(8, 2), next_obs=torch.randn(8, 4))
    loss, parts = policy.compute_loss(batch, torch.Generator().manual_seed(0))
    loss.backward()
    assert set(parts) == {"loss"}
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.time_mlp.parameters())


def test_deterministic_predict_is_repeatable_and_survives_save_load(tiny_trained, tmp_path):
    observations = np.random.default_rng(0).uniform(-10, 10, size=(32, 4)).astype(np.float32)
    first, _ = tiny_trained.predict(observations, deterministic=True)
    torch.manual_seed(123)  # the global RNG does not matter
    second, _ = tiny_trained.predict(observations, deterministic=True)
    np.testing.assert_array_equal(first, second)
    path = tmp_path / "diffusion.safetensors"
    tiny_trained.save(path)
    loaded = load_policy(path, device="cpu")
    assert isinstance(loaded, DiffusionPolicy)
    np.testing.assert_array_equal(loaded.predict(observations, deterministic=True)[0], first)


def test_stochastic_predict_varies_and_follows_torch_seed(tiny_trained):
    observations = np.zeros((64, 4), dtype=np.float32)
    torch.manual_seed(0)
    first, _ = tiny_trained.predict(observations, deterministic=False)
    second, _ = tiny_trained.predict(observations, deterministic=False)
    assert not np.allclose(first, second)
    assert np.std(first, axis=0).max() > 0  # different noise per row too
    torch.manual_seed(0)
    np.testing.assert_array_equal(tiny_trained.predict(observations, deterministic=False)[0], first)


def test_ddim_is_deterministic_given_noise_and_stays_in_clip_range(
    tiny_trained, intersection_demos
):
    obs = torch.randn(16, 4)
    noise = 3 * torch.randn(16, 2)
    with torch.no_grad():
        first, second = tiny_trained.sample(obs, noise), tiny_trained.sample(obs, noise)
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    assert torch.all(first >= tiny_trained.sample_low) and torch.all(
        first <= tiny_trained.sample_high
    )
    # The clip range is the demos' normalized action range widened by clip_margin (0.1) of its
    # span on each side, cut to the action bounds.
    acts = tiny_trained.action_normalizer(torch.as_tensor([[-1.0, -1.0], [1.0, 1.0]]))
    demo = tiny_trained.action_normalizer(torch.as_tensor(intersection_demos.actions))
    low, high = demo.min(dim=0).values, demo.max(dim=0).values
    span = high - low
    torch.testing.assert_close(tiny_trained.sample_low, torch.maximum(low - 0.1 * span, acts[0]))
    torch.testing.assert_close(tiny_trained.sample_high, torch.minimum(high + 0.1 * span, acts[1]))


def _linear_expert_demos(n: int, seed: int) -> Demos:
    """x ~ U(-1, 1)^2, the expert's a = (0.8 x0 - 0.4 x1, 0.5 x1), and x' = x + 0.2 a."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    act = np.stack([0.8 * obs[:, 0] - 0.4 * obs[:, 1], 0.5 * obs[:, 1]], axis=1)
    return Demos.from_arrays(obs, act, obs + 0.2 * act)


def test_diffuse_next_state_learns_actions_and_next_states_from_the_observation():
    """Diffusing [a_t, x_{t+1}] jointly, the action block of a deterministic sample is the
    expert's action and the state block its next state, both far closer than the demos' mean
    (the best an observation-blind sampler does); the states are closer than x_t itself too.
    Measured: 0.001, 0.0003 and 0.013 of the mean's squared error (deterministic actions,
    states, sampled actions), 0.01 of x_t's."""
    demos, held_out = _linear_expert_demos(512, seed=0), _linear_expert_demos(200, seed=1)
    box = spaces.Box(-1, 1, (2,), np.float32)
    policy = DiffusionPolicy(box, box, diffuse_next_state=True, hidden_dim=64, n_layers=2,
                             learning_rate=3e-3, seed=0)  # fmt: skip
    assert policy.sample_dim == 2 + 2
    log = policy.learn_from_demos(demos, n_epochs=150, batch_size=256)
    assert np.isfinite(log[-1]["loss"]) and policy.sample_low.shape == (4,)
    actions, _ = policy.predict(held_out.observations, deterministic=True)
    assert actions.shape == (200, 2)
    with torch.no_grad():
        obs = policy.obs_normalizer(torch.as_tensor(held_out.observations))
        noise = policy.fixed_noise.expand(len(obs), 4)
        states = policy.obs_normalizer.unnormalize(policy.sample(obs, noise)[:, 2:]).numpy()
    stochastic, _ = policy.predict(held_out.observations, deterministic=False)
    for predicted, expected, ratio in (
        (actions, held_out.actions, 0.1),
        (states, held_out.next_observations, 0.1),
        (stochastic, held_out.actions, 0.2),
    ):
        error = np.mean((predicted - expected) ** 2)
        mean_baseline = np.mean((expected - expected.mean(axis=0)) ** 2)
        assert error < ratio * mean_baseline, (error, mean_baseline)
    standing_still = np.mean((held_out.observations - held_out.next_observations) ** 2)
    assert np.mean((states - held_out.next_observations) ** 2) < 0.1 * standing_still
    assert policy._get_constructor_parameters()["diffuse_next_state"] is True


def test_recovers_both_modes_of_a_bimodal_expert_where_bc_averages():
    rng = np.random.default_rng(0)
    n = 512
    obs = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    act = (rng.choice([-1.0, 1.0], (n, 1)) + 0.05 * rng.standard_normal((n, 1))).astype(np.float32)
    demos = Demos.from_arrays(obs, act, obs + 0.1 * act)
    obs_space = spaces.Box(-1, 1, (1,), np.float32)
    act_space = spaces.Box(-2, 2, (1,), np.float32)
    settings = dict(hidden_dim=64, n_layers=3, learning_rate=1e-3, seed=0)
    test_obs = np.linspace(-1, 1, 400, dtype=np.float32)[:, None]

    diffusion = DiffusionPolicy(obs_space, act_space, **settings)
    diffusion.learn_from_demos(demos, n_epochs=300, batch_size=256)
    torch.manual_seed(0)
    sampled = diffusion.predict(test_obs, deterministic=False)[0][:, 0]
    near_plus, near_minus = np.mean(np.abs(sampled - 1) < 0.3), np.mean(np.abs(sampled + 1) < 0.3)
    assert near_plus > 0.2 and near_minus > 0.2, (near_plus, near_minus)
    assert np.mean(np.abs(sampled) < 0.5) < 0.1
    # The deterministic action is one of the modes, not their average.
    deterministic = diffusion.predict(test_obs, deterministic=True)[0][:, 0]
    assert np.mean(np.abs(np.abs(deterministic) - 1) < 0.3) > 0.9

    bc = BC(obs_space, act_space, **settings)
    bc.learn_from_demos(demos, n_epochs=300, batch_size=256)
    assert np.mean(np.abs(bc.predict(test_obs, deterministic=True)[0])) < 0.3


def test_modes_follow_the_observation():
    """Expert modes a = 2 x +- 0.5: an observation-blind sampler would spread over [-2.5, 2.5]
    (measured 0.14 of its samples within 0.2 of a mode of the given x)."""
    rng = np.random.default_rng(1)
    n = 1024
    obs = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    act = (2 * obs + rng.choice([-0.5, 0.5], (n, 1)) + 0.03 * rng.standard_normal((n, 1))).astype(
        np.float32
    )
    demos = Demos.from_arrays(obs, act, obs)
    policy = DiffusionPolicy(
        spaces.Box(-1, 1, (1,), np.float32),
        spaces.Box(-3, 3, (1,), np.float32),
        hidden_dim=64,
        n_layers=3,
        learning_rate=1e-3,
        seed=0,
    )
    policy.learn_from_demos(demos, n_epochs=200, batch_size=256)
    test_obs = np.linspace(-0.9, 0.9, 300, dtype=np.float32)[:, None]
    torch.manual_seed(0)
    sampled = policy.predict(test_obs, deterministic=False)[0]
    distance = np.minimum(
        np.abs(sampled - (2 * test_obs + 0.5)), np.abs(sampled - (2 * test_obs - 0.5))
    )
    # Measured: 0.50 here, 0.14 for the same policy with the observation zeroed in the denoiser.
    assert np.mean(distance < 0.2) > 0.35, np.mean(distance < 0.2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_diffusion_steps": 1}, "n_diffusion_steps"),
        ({"n_inference_steps": 0}, "n_inference_steps"),
        ({"n_diffusion_steps": 10, "n_inference_steps": 11}, "n_inference_steps"),
        ({"time_embedding_dim": 1}, "time_embedding_dim"),
        ({"clip_margin": -0.1}, "clip_margin"),
    ],
)
def test_bad_arguments_raise(intersection_env, kwargs, match):
    with pytest.raises(ValueError, match=match):
        _tiny(intersection_env, **kwargs)


def test_clip_margin_none_disables_clamping(intersection_env, intersection_demos):
    policy = _tiny(intersection_env, clip_margin=None)
    policy.learn_from_demos(intersection_demos, n_epochs=2, batch_size=64)
    assert torch.all(torch.isinf(policy.sample_low)) and torch.all(torch.isinf(policy.sample_high))
    actions, _ = policy.predict(np.zeros((3, 4), np.float32), deterministic=True)
    assert np.all(np.isfinite(actions))
