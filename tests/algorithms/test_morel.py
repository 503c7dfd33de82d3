"""Method tests of MOReL: the batched ensemble, USAD, the pessimistic MDP's HALT, the reward,
the SB3 actor in our checkpoint format."""

from __future__ import annotations

import ast
import json
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from safetensors import safe_open

from sb3_decil import Demos, DemosError, HyperparameterError, load_policy, rewards
from sb3_decil.algorithms import REWARD_FUNCTIONS, EnsembleMLP, MOReL, MOReLRun, PessimisticMDP
from sb3_decil.algorithms import morel as morel_module
from sb3_decil.algorithms.morel import max_pairwise_distance
from sb3_decil.envs import ENVS, INTERSECTION_ID, EnvEntry, register_env
from sb3_decil.envs.intersection import intersection_reward
from sb3_decil.evaluation import evaluate
from sb3_decil.rewards import KnownReward

FAR = np.random.default_rng(1).uniform(-40, 40, (500, 4)).astype(np.float32)
"""Random states mostly far outside the demos' region (robot x in [-10, 10] there)."""
FAR_ACTIONS = np.random.default_rng(2).uniform(-1, 1, (500, 2)).astype(np.float32)


@pytest.fixture(scope="module")
def morel(intersection_env, intersection_demos) -> MOReL:
    """MOReL with default models, trained on the 10 demos with one PPO update."""
    policy = MOReL(
        intersection_env.observation_space, intersection_env.action_space, seed=0, rl_steps=2048
    )
    policy.learn_from_demos(intersection_demos)
    return policy


def test_ensemble_is_one_batched_module_of_independent_mlps():
    torch.manual_seed(0)
    ensemble = EnsembleMLP(3, 5, 2, hidden_dim=8, n_layers=2)
    assert [tuple(w.shape) for w in ensemble.weights] == [(3, 5, 8), (3, 8, 8), (3, 8, 2)]
    x = torch.randn(7, 5)
    out = ensemble(x)
    assert out.shape == (3, 7, 2)
    for member in range(3):
        h = x
        for layer, (w, b) in enumerate(zip(ensemble.weights, ensemble.biases, strict=True)):
            h = h @ w[member] + b[member]
            h = torch.relu(h) if layer < 2 else h
        torch.testing.assert_close(out[member], h)
    assert not torch.allclose(out[0], out[1])  # independently initialized members
    with torch.no_grad():
        ensemble.weights[0][1].add_(1.0)
    changed = ensemble(x)
    torch.testing.assert_close(changed[0], out[0])
    torch.testing.assert_close(changed[2], out[2])


def test_disagreement_is_the_largest_pairwise_distance():
    predictions = torch.tensor(
        [[[0.0, 0.0], [1.0, 1.0]], [[3.0, 4.0], [1.0, 1.0]], [[0.0, 1.0], [1.0, 2.0]]]
    )  # 3 members, 2 rows
    torch.testing.assert_close(max_pairwise_distance(predictions), torch.tensor([5.0, 1.0]))


def test_usad_threshold_is_the_largest_disagreement_on_the_demos(morel, intersection_demos):
    on_data = morel.disagreement(intersection_demos.observations, intersection_demos.actions)
    assert morel.usad_threshold == pytest.approx(float(on_data.max()), rel=1e-6)
    assert not morel.is_unknown(intersection_demos.observations, intersection_demos.actions).any()


def test_disagreement_is_larger_off_data_than_on_data(morel, intersection_demos):
    on_data = morel.disagreement(intersection_demos.observations, intersection_demos.actions)
    off_data = morel.disagreement(FAR, FAR_ACTIONS)
    assert np.median(off_data) > 5 * np.median(on_data)
    assert morel.is_unknown(FAR, FAR_ACTIONS).mean() > 0.9


def test_halt_triggers_off_data_and_not_on_data(morel, intersection_demos):
    first = np.append(True, np.diff(intersection_demos.episode_index) != 0)
    starts, actions = intersection_demos.observations[first], intersection_demos.actions[first]
    env = morel.pessimistic_mdp(starts[:1], horizon=20)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, starts[0])
    next_obs, reward, terminated, truncated, info = env.step(actions[0])
    assert not info["halt"] and not terminated and not truncated
    assert reward != -morel.halt_penalty

    far_state = starts[:1] + np.float32([0.0, 30.0, 0.0, -30.0])
    env = morel.pessimistic_mdp(far_state, horizon=20)
    obs, _ = env.reset(seed=0)
    halted_obs, reward, terminated, truncated, info = env.step(actions[0])
    assert info["halt"] and terminated and not truncated
    assert reward == -morel.halt_penalty
    assert info["disagreement"] > morel.usad_threshold
    np.testing.assert_array_equal(halted_obs, obs)


@pytest.mark.filterwarnings("ignore:.*infinity")
def test_pessimistic_mdp_steps_with_an_ensemble_member_and_truncates(morel, intersection_demos):
    start = intersection_demos.observations[:1]
    action = intersection_demos.actions[:1]
    env = PessimisticMDP(morel, start, horizon=2, reward_fn=intersection_reward)
    env.reset(seed=3)
    next_obs, reward, terminated, truncated, _ = env.step(action[0])
    members, _ = morel.model_step(start, action)
    assert any(np.array_equal(next_obs, m[0]) for m in members)
    assert reward == pytest.approx(float(intersection_reward(start, action, next_obs[None])[0]))
    truncated = env.step(action[0])[3]
    assert truncated  # horizon 2
    check_env(env, skip_render_check=True)
    chosen = set()
    for seed in range(40):  # the member is drawn at random each step
        env.reset(seed=seed)
        next_obs = env.step(action[0])[0]
        chosen |= {i for i, m in enumerate(members) if np.array_equal(next_obs, m[0])}
    assert len(chosen) > 1


def test_known_intersection_reward_matches_the_env():
    env = gym.make(INTERSECTION_ID)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        action = rng.uniform(-1.5, 1.5, 2).astype(np.float32)  # norms above 1 are rescaled
        next_obs, reward, *_ = env.step(action)
        assert float(intersection_reward(obs[None], action[None], next_obs[None])[0]) == (
            pytest.approx(reward, abs=1e-5)
        )
        obs = next_obs


def test_learned_reward_fits_the_demo_rewards(morel, intersection_demos):
    # in raw reward units (measured: mean error 0.024 at a reward std of 0.49; in standardized
    # units it would be 0.80)
    predicted = morel.predict_reward(intersection_demos.observations, intersection_demos.actions)
    rewards = intersection_demos.rewards
    assert np.corrcoef(predicted, rewards)[0, 1] > 0.95
    assert np.abs(predicted - rewards).mean() < 0.1 * rewards.std()


def test_checkpoint_holds_the_sb3_actor_weights(morel, intersection_demos, tmp_path):
    path = tmp_path / "morel.safetensors"
    morel.save(path)
    with safe_open(str(path), framework="pt") as handle:
        keys = set(handle.keys())
        header = json.loads(handle.metadata()["sb3_decil"])
    assert {"actor.action_net.weight", "actor.log_std", "threshold"} <= keys
    assert any(key.startswith("dynamics.weights.") for key in keys)
    assert header["class"] == "sb3_decil.MOReL"
    loaded = load_policy(path)
    assert type(loaded) is MOReL
    assert loaded.usad_threshold == morel.usad_threshold
    np.testing.assert_array_equal(
        loaded.disagreement(FAR, FAR_ACTIONS), morel.disagreement(FAR, FAR_ACTIONS)
    )


def test_training_leaves_the_global_generators_alone(intersection_env, intersection_demos):
    policy = MOReL(
        intersection_env.observation_space,
        intersection_env.action_space,
        seed=0,
        hidden_dim=16,
        rl_steps=2048,
    )
    np.random.seed(123)  # noqa: NPY002  (the legacy global generator SB3 reseeds)
    torch.manual_seed(123)
    expected = (np.random.get_state()[1].copy(), torch.get_rng_state().clone())  # noqa: NPY002
    policy.learn_from_demos(intersection_demos, n_epochs=2)
    np.testing.assert_array_equal(np.random.get_state()[1], expected[0])  # noqa: NPY002
    assert torch.equal(torch.get_rng_state(), expected[1])


def test_training_makes_no_sb3_log_folder(
    intersection_env, intersection_demos, tmp_path, monkeypatch
):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    policy = MOReL(
        intersection_env.observation_space, intersection_env.action_space, seed=0, rl_steps=64
    )
    policy.learn_from_demos(intersection_demos, n_epochs=1)
    assert policy.training_info["rl_steps"] > 0
    assert list(tmp_path.glob("SB3-*")) == []


def _without_rewards(demos: Demos) -> Demos:
    return Demos(demos.observations, demos.actions, demos.next_observations, demos.episode_index)


def _small_morel(env, **kwargs) -> MOReL:
    """A MOReL that trains in a second: tiny models, one 64-step PPO update."""
    small = {"hidden_dim": 16, "n_layers": 1, "rl_steps": 64, "rl_n_envs": 1, "rl_n_steps": 64}
    return MOReL(env.observation_space, env.action_space, **{**small, **kwargs})


def test_a_learned_reward_needs_demo_rewards(intersection_env, intersection_demos):
    demos = _without_rewards(intersection_demos)
    spaces = (intersection_env.observation_space, intersection_env.action_space)
    with pytest.raises(DemosError, match="needs demos with rewards"):
        MOReL(*spaces, seed=0).learn_from_demos(demos)
    known = MOReL(*spaces, seed=0, reward="intersection", rl_steps=0)
    assert known.reward_model is None
    known.learn_from_demos(demos, n_epochs=2)
    with pytest.raises(RuntimeError, match="known reward"):
        known.predict_reward(demos.observations, demos.actions)


def test_a_reward_fn_stands_in_for_missing_demo_rewards(intersection_env, intersection_demos):
    # what the "needs demos with rewards" error advises: pass reward_fn
    demos = _without_rewards(intersection_demos)
    policy = _small_morel(intersection_env, seed=0)
    policy.learn_from_demos(demos, gradient_steps=2, reward_fn=intersection_reward)
    assert np.isfinite(policy.training_info["model_return"])


@pytest.mark.parametrize(
    ("reward_fn", "error", "match"),
    [
        ("not callable", TypeError, "reward_fn must be callable"),
        (lambda o, a, n: None, ValueError, r"returned None: it must return one reward per row"),
        (lambda o, a, n: np.zeros(0), ValueError, r"one reward per row, shape \(1,\), got \(0,\)"),
        (lambda o, a, n: np.full(len(o), np.nan), ValueError, "returned a NaN or inf reward"),
        (lambda o, a, n: np.zeros((len(o), 2)), ValueError, r"shape \(1,\), got \(1, 2\)"),
        (lambda o, a, n: {}["the user's own bug"], KeyError, "the user's own bug"),
    ],
)
def test_a_bad_reward_fn_is_refused_before_any_fitting(
    intersection_env, intersection_demos, reward_fn, error, match
):
    policy = MOReL(intersection_env.observation_space, intersection_env.action_space, seed=0)
    with pytest.raises(error, match=match):
        policy.learn_from_demos(intersection_demos, reward_fn=reward_fn)
    assert not bool(policy.obs_normalizer.fitted)


def test_bad_training_arguments_are_refused_before_any_fitting(
    intersection_env, intersection_demos
):
    spaces = (intersection_env.observation_space, intersection_env.action_space)
    policy = MOReL(*spaces, seed=0)
    with pytest.raises(ValueError, match="batch_size"):
        policy.learn_from_demos(intersection_demos, batch_size=0)
    noisy = Demos(
        intersection_demos.observations,
        intersection_demos.actions,
        intersection_demos.next_observations,
        intersection_demos.episode_index,
        intersection_demos.rewards,
        action_executed=np.zeros(len(intersection_demos), bool),
    )
    with pytest.raises(DemosError, match="every step of these demos has action_executed False"):
        policy.learn_from_demos(noisy)
    assert not bool(policy.obs_normalizer.fitted)
    with pytest.raises(RuntimeError, match="not trained yet"):
        policy.pessimistic_mdp(intersection_demos.observations[:2])


def test_the_threshold_is_scaled_and_set_on_the_executed_steps_only(
    intersection_env, intersection_demos
):
    # the unexecuted steps are moved off the data, where the ensemble disagrees more
    executed = np.arange(len(intersection_demos)) % 3 != 0
    shift = np.where(executed[:, None], 0.0, 20.0).astype(np.float32)
    demos = Demos(
        intersection_demos.observations + shift,
        intersection_demos.actions,
        intersection_demos.next_observations + shift,
        intersection_demos.episode_index,
        intersection_demos.rewards,
        action_executed=executed,
    )
    policy = _small_morel(intersection_env, seed=0, threshold_scale=0.5, rl_steps=0, bc_init=False)
    actor_before = {k: v.clone() for k, v in policy.actor.state_dict().items()}
    policy.learn_from_demos(demos, gradient_steps=30)
    disagreement = policy.disagreement(demos.observations, demos.actions)
    assert policy.usad_threshold == pytest.approx(0.5 * disagreement[executed].max(), rel=1e-6)
    assert disagreement.max() > 2 * disagreement[executed].max()  # the test tells them apart
    for key, value in policy.actor.state_dict().items():  # bc_init=False, rl_steps=0
        torch.testing.assert_close(value, actor_before[key], rtol=0, atol=0)


@pytest.mark.parametrize("start_states", ["initial", "all"])
def test_the_pessimistic_mdp_starts_where_start_states_says(
    intersection_env, intersection_demos, start_states
):
    policy = _small_morel(intersection_env, seed=0, start_states=start_states, rl_steps=0)
    policy.learn_from_demos(intersection_demos, gradient_steps=2)
    env = policy.run.rl_env(intersection_demos, None)()
    scale = policy.obs_normalizer.scale.numpy()
    mean = policy.obs_normalizer.mean.numpy()
    starts = {tuple(np.round(env.reset(seed=s)[0] * scale + mean, 3)) for s in range(200)}
    first = np.r_[True, np.diff(intersection_demos.episode_index) != 0]
    initial = {tuple(np.round(o, 3)) for o in intersection_demos.observations[first]}
    if start_states == "initial":
        assert starts <= initial
    else:
        assert len(starts - initial) > 50


def test_a_seed_beyond_numpys_range_trains(intersection_env, intersection_demos):
    # SB3 seeds NumPy's legacy generator, which takes seeds below 2**32 only
    policy = _small_morel(intersection_env)
    policy.learn_from_demos(intersection_demos, gradient_steps=2, seed=2**40)
    assert policy.training_info["rl_steps"] == 64


def test_the_pessimistic_mdp_refuses_bad_inputs(morel, intersection_demos):
    start = intersection_demos.observations[:2]
    with pytest.raises(ValueError, match="start_states must be finite"):
        PessimisticMDP(morel, np.full_like(start, np.nan), horizon=2)
    with pytest.raises(ValueError, match="horizon must be an integer"):
        PessimisticMDP(morel, start, horizon=2.5)
    env = PessimisticMDP(morel, start, horizon=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be finite, got NaN"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ValueError, match=r"action must be 2 numbers, got \(3,\)"):
        env.step(np.zeros(3, np.float32))


@pytest.mark.slow
def test_default_morel_improves_on_its_bc_initialization(intersection_env, intersection_demos):
    spaces = (intersection_env.observation_space, intersection_env.action_space)
    bc_only = MOReL(*spaces, seed=0, rl_steps=0)
    bc_only.learn_from_demos(intersection_demos)
    full = MOReL(*spaces, seed=0)
    full.learn_from_demos(intersection_demos)
    assert full.training_info["halt_rate"] < 0.3
    before = evaluate(bc_only, INTERSECTION_ID, 100, seed=10_000)
    after = evaluate(full, INTERSECTION_ID, 100, seed=10_000)
    # measured (seed 0, 200 episodes): BC initialization 14.60, after PPO 15.58
    assert after.mean > before.mean + 0.3, (before, after)


def test_the_run_trains_the_policys_networks(intersection_env, intersection_demos):
    policy = _small_morel(intersection_env, seed=0)
    assert isinstance(policy.run, MOReLRun) and policy.run.policy is policy
    log = policy.learn_from_demos(intersection_demos, gradient_steps=2)
    assert log[-1]["steps"] == 2 and policy.training_info is policy.run.training_info
    assert policy.training_info["threshold"] == policy.usad_threshold < np.inf
    assert not any(key.startswith("run.") for key in policy.state_dict())


def test_morel_builds_on_the_meta_device_with_its_actor(intersection_env):
    # what load_policy's layout check builds: every tensor, SB3's actor-critic included, on meta
    spaces = (intersection_env.observation_space, intersection_env.action_space)
    with torch.device("meta"):
        skeleton = MOReL(*spaces, device="meta", n_models=2, hidden_dim=8)
    assert skeleton.actor.device.type == "meta"
    real = MOReL(*spaces, n_models=2, hidden_dim=8)
    assert {k: v.shape for k, v in skeleton.state_dict().items()} == {
        k: v.shape for k, v in real.state_dict().items()
    }
    assert any(key.startswith("actor.mlp_extractor.") for key in skeleton.state_dict())
    assert all(v.device.type == "meta" for v in skeleton.state_dict().values())


def test_a_reward_declared_by_an_env_registration_is_known_to_morel(
    intersection_env, intersection_demos, monkeypatch
):
    assert ENVS[INTERSECTION_ID].reward.function is REWARD_FUNCTIONS["intersection"]

    def zero_reward(observations, actions, next_observations):
        return np.zeros(len(observations))

    env_id = "sb3_decil_test/ZeroReward-v0"
    for registry in (REWARD_FUNCTIONS, ENVS, gym.registry):  # restored after the test
        monkeypatch.setitem(registry, "zero" if registry is REWARD_FUNCTIONS else env_id, None)
    del gym.registry[env_id]  # absent for register_env (the undo above still removes it)
    entry = EnvEntry(make_expert=lambda: None, reward=KnownReward("zero", zero_reward))
    register_env(env_id, "sb3_decil.envs.intersection:IntersectionEnv", entry)
    assert REWARD_FUNCTIONS["zero"] is zero_reward
    policy = _small_morel(intersection_env, seed=0, reward="zero", rl_steps=0)
    assert policy.reward_model is None
    policy.learn_from_demos(intersection_demos, gradient_steps=2)
    env = policy.pessimistic_mdp(intersection_demos.observations[:1], horizon=3)
    env.reset(seed=0)
    assert env.step(intersection_demos.actions[0])[1] == 0.0
    with pytest.raises(
        HyperparameterError, match=r"'learned' or one of \['intersection', 'zero'\]"
    ):
        _small_morel(intersection_env, reward="nope")
    with pytest.raises(ValueError, match="other than 'learned'"):
        KnownReward("learned", zero_reward)


def test_morel_and_the_reward_registry_import_no_env_module():
    for module in (morel_module, rewards):
        tree = ast.parse(Path(module.__file__).read_text())
        imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)} | {
            alias.name
            for node in ast.walk(tree)
            if isinstance(node, ast.Import)
            for alias in node.names
        }
        assert not {name for name in imported if name and name.startswith("sb3_decil.envs")}
