"""Discrete action spaces: BC, NoisyBC and DeCIL clone CartPole's scripted expert (logits and
cross-entropy); predict returns SB3's int64 actions, argmax or a sample from the policy's own
generator; checkpoints, K runs and the harness's checks hold for them."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_decil import BC, DeCIL, Demos, HyperparameterError, load_policy, make_expert
from sb3_decil.data import TransitionBatch
from sb3_decil.envs import CARTPOLE_ID
from sb3_decil.evaluation import evaluate, evaluate_under_noise
from sb3_decil.trainer import learn_many
from tests.helpers import DISCRETE_POLICIES, POLICY_FACTORIES, TINY, assert_same_training

CARTPOLE_NETWORK = {"hidden_dim": 64, "n_layers": 2}
CARTPOLE_STEPS = 2000
"""Gradient steps of 256 transitions on the 10 demos (5000 transitions). Measured over 20
episodes (seeds 0, 1, 2): BC 500, 500, 500 (2 s of training on one thread), DeCIL 500, 500,
496.75 (5 s); with 1000 steps DeCIL had 454.65-477.05, close to the threshold."""
CLONED = 450.0
"""What a clone must reach on CartPole-v1 (mean of 20 episodes; the expert scores 500, a
constant action ~9 and uniformly random actions ~22)."""


@pytest.fixture(scope="module")
def env():
    return gym.make(CARTPOLE_ID)


@pytest.fixture(scope="module")
def demos(env):
    return Demos.collect(env, make_expert(CARTPOLE_ID), n_episodes=10, seed=0)


_trained: dict[str, object] = {}


@pytest.fixture(scope="module")
def trained(env, demos):
    def get(name):
        if name not in _trained:
            policy = POLICY_FACTORIES[name](
                env.observation_space, env.action_space, seed=0, **CARTPOLE_NETWORK
            )
            policy.learn_from_demos(demos, gradient_steps=CARTPOLE_STEPS, batch_size=256)
            _trained[name] = policy
        return _trained[name]

    return get


class _Constant:
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.zeros(len(observation), dtype=np.int64), state


class _Random:
    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.rng.integers(0, 2, size=len(observation)), state


@pytest.mark.slow
@pytest.mark.parametrize("name", ["BC", "DeCIL", "NoisyBC"])
def test_a_clone_of_the_cartpole_expert_balances_the_pole(name, trained, demos):
    assert demos.discrete_actions and demos.actions.dtype == np.int64 and len(demos) == 5000
    ours = evaluate(trained(name), CARTPOLE_ID, 20, seed=10_000)
    constant = evaluate(_Constant(), CARTPOLE_ID, 20, seed=10_000)
    random = evaluate(_Random(), CARTPOLE_ID, 20, seed=10_000)
    print(f"{name} {ours}, constant {constant}, random {random}")
    assert ours.mean >= CLONED
    assert max(constant.mean, random.mean) < 50  # the threshold is far above doing nothing


@pytest.mark.parametrize("name", DISCRETE_POLICIES)
def test_predict_returns_sb3s_discrete_actions(name, trained, demos, env):
    policy = trained(name)
    obs = demos.observations[:7]
    actions, _ = policy.predict(obs, deterministic=True)
    assert actions.shape == (7,) and actions.dtype == np.int64
    single, _ = policy.predict(obs[0], deterministic=True)
    assert isinstance(single, np.ndarray) and single.shape == () and single.dtype == np.int64
    assert single == actions[0] and env.action_space.contains(single.item())
    forward = policy(torch.as_tensor(obs), deterministic=True)
    assert forward.dtype == torch.int64 and forward.tolist() == actions.tolist()
    # as SB3's own PPO would answer on CartPole: (n_envs,) int64 from a batch, () from one obs
    venv = make_vec_env(CARTPOLE_ID, n_envs=2, seed=3)
    mean, _ = evaluate_policy(policy, venv, n_eval_episodes=2)
    assert mean > 0


@pytest.mark.parametrize("name", ["BC", "DeCIL"])
def test_deterministic_is_the_argmax_and_sampling_uses_the_policys_generator(name, env):
    policy = POLICY_FACTORIES[name](env.observation_space, env.action_space, seed=5, **TINY)
    obs = np.random.default_rng(0).normal(size=(4000, 4)).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # untrained: its initial logits are near uniform
        greedy, _ = policy.predict(obs, deterministic=True)
        logits = policy._act(policy.obs_normalizer(torch.as_tensor(obs))).detach()
        np.testing.assert_array_equal(greedy, logits.argmax(-1).numpy())
        torch.manual_seed(0)
        expected_global = torch.rand(3)
        torch.manual_seed(0)
        first, _ = policy.predict(obs)
        assert torch.equal(torch.rand(3), expected_global)  # the global generator is not used
        second, _ = policy.predict(obs)
        twin = POLICY_FACTORIES[name](env.observation_space, env.action_space, seed=5, **TINY)
        twin_first, _ = twin.predict(obs)
        policy.set_sampling_seed(123)
        again = policy.predict(obs)[0]
        policy.set_sampling_seed(123)
        np.testing.assert_array_equal(policy.predict(obs)[0], again)
    np.testing.assert_array_equal(first, twin_first)  # the seed setting seeds the sampling
    assert not np.array_equal(first, second)  # the stream moves on
    # the samples follow the softmax: their share of action 1 is the mean probability
    share = torch.softmax(logits, -1)[:, 1].mean().item()
    assert abs(first.mean() - share) < 0.03
    with pytest.raises(HyperparameterError, match="seed must be None or an int"):
        policy.set_sampling_seed(-1)


def test_the_discrete_loss_is_the_cross_entropy_of_the_logits():
    """Recomputed in NumPy on random logits: the mean of log(sum_j exp(z_j)) - z_a over rows,
    and the continuous loss stays the MSE."""
    rng = np.random.default_rng(1)
    logits, labels = rng.normal(size=(32, 5)) * 3, rng.integers(0, 5, size=32)
    expected = np.mean(np.log(np.exp(logits).sum(axis=1)) - logits[np.arange(32), labels])
    obs = torch.zeros(32, 2)
    batch = TransitionBatch(obs, torch.as_tensor(labels), obs)
    loss = batch.action_loss(torch.as_tensor(logits, dtype=torch.float32))
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    targets = torch.as_tensor(rng.normal(size=(32, 5)), dtype=torch.float32)
    continuous = TransitionBatch(obs, targets, obs).action_loss(torch.zeros(32, 5))
    assert continuous.item() == pytest.approx(float((targets**2).mean()), rel=1e-6)


def test_sampled_actions_follow_the_learned_probabilities_and_the_greedy_one_their_mode():
    """An expert that picks action 1 with probability 0.8 whatever it sees: trained with
    cross-entropy, BC's softmax learns 0.8, its samples pick 1 that often (not half the time, as
    a sampler blind to the logits would) and its deterministic action is always 1."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(4000, 2)).astype(np.float32)
    actions = (rng.random(4000) < 0.8).astype(np.int64)
    box = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    policy = BC(box, spaces.Discrete(2), seed=0, learning_rate=1e-2, **TINY)
    policy.learn_from_demos(Demos.from_arrays(obs, actions, obs), gradient_steps=200,
                            batch_size=1000)  # fmt: skip
    with torch.no_grad():
        logits = policy._act(policy.obs_normalizer(torch.as_tensor(obs)))
    learned = torch.softmax(logits, -1)[:, 1]
    assert abs(learned.mean().item() - 0.8) < 0.03
    sampled, _ = policy.predict(obs, deterministic=False)
    assert abs(sampled.mean() - learned.mean().item()) < 0.03  # binomial SEM 0.006
    assert np.all(policy.predict(obs, deterministic=True)[0] == 1)


@pytest.mark.parametrize("name", DISCRETE_POLICIES)
def test_a_checkpoint_keeps_the_discrete_space_and_the_actions(name, trained, demos, tmp_path):
    policy = trained(name)
    policy.save(tmp_path / "policy.safetensors")
    loaded = load_policy(tmp_path / "policy.safetensors")
    assert loaded.action_space == spaces.Discrete(2) and loaded.discrete_actions
    obs = demos.observations
    np.testing.assert_array_equal(
        loaded.predict(obs, deterministic=True)[0], policy.predict(obs, deterministic=True)[0]
    )


def test_a_discrete_space_with_a_start_maps_classes_to_its_actions(tmp_path):
    space = spaces.Discrete(3, start=-1)  # actions -1, 0, 1
    obs = np.random.default_rng(0).normal(size=(300, 2)).astype(np.float32)
    actions = np.sign(obs[:, 0]).astype(np.int64) * (np.abs(obs[:, 0]) > 0.4)
    demos = Demos.from_arrays(obs, actions, obs)
    obs_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    policy = BC(obs_space, space, seed=0, learning_rate=1e-2, **TINY)
    policy.learn_from_demos(demos, gradient_steps=300, batch_size=300, seed=0)
    predicted, _ = policy.predict(obs, deterministic=True)
    assert set(np.unique(predicted)) <= {-1, 0, 1}
    assert np.mean(predicted == actions) > 0.9
    policy.save(tmp_path / "start.safetensors")
    assert load_policy(tmp_path / "start.safetensors").action_space == space
    with pytest.raises(ValueError, match=r"action 2 \(row 0\), outside the action space"):
        policy.learn_from_demos(Demos.from_arrays(obs[:2], np.array([2, 0]), obs[:2]))


@pytest.mark.parametrize("name", ["BC", "NoisyBC", "DeCIL"])
def test_k_discrete_runs_at_once_end_as_each_run_alone(name, env, demos):
    def build(seed):
        return POLICY_FACTORIES[name](env.observation_space, env.action_space, seed=seed, **TINY)

    runs = [demos.select_episodes([0]), demos.select_episodes([1])]
    together = [build(0), build(1)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # batched: no "one after another" warning
        learn_many(together, runs, gradient_steps=5, batch_size=64)
    for seed, data in enumerate(runs):
        alone = build(seed)
        alone.learn_from_demos(data, gradient_steps=5, batch_size=64)
        assert_same_training(together[seed], alone)


def test_decils_state_block_still_denoises_and_its_filters_act(trained, demos):
    policy = trained("DeCIL")
    actions, states = policy.denoise(demos.observations[:50], demos.next_observations[:50])
    assert actions.shape == (50,) and actions.dtype == np.int64
    assert np.mean(actions == demos.actions[:50]) > 0.9
    assert np.abs(states - demos.next_observations[:50]).mean() < 0.1
    filtered = trained("DeCIL-adaptive")
    action, state = filtered.predict(demos.observations[:3], episode_start=np.ones(3, bool))
    assert action.shape == (3,) and action.dtype == np.int64 and state is not None
    with pytest.raises(HyperparameterError, match="variant='joint' needs a Box action space"):
        DeCIL(policy.observation_space, policy.action_space, variant="joint")


def test_noise_evaluation_of_a_discrete_policy_perturbs_observations_only(trained):
    policy = trained("BC")
    with pytest.raises(ValueError, match="class indices that take no noise.*act_mode=None"):
        evaluate_under_noise(policy, CARTPOLE_ID, [0.0], n_episodes=1)
    rows = evaluate_under_noise(policy, CARTPOLE_ID, [0.0, 0.2], n_episodes=2, act_mode=None)
    assert rows[0].mean_return == 500 and rows[1].n_episodes == 2


def test_an_untrained_discrete_policy_acts_with_a_warning(env):
    policy = BC(env.observation_space, env.action_space, seed=0, **TINY)
    with pytest.warns(UserWarning, match="BC is not trained yet"):
        action, _ = policy.predict(env.reset(seed=0)[0])
    assert env.action_space.contains(action.item())
