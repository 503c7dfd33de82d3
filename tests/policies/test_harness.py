"""The shared harness: every sb3_decil policy must pass these tests."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_decil import (
    BC,
    CheckpointError,
    DeCIL,
    HyperparameterError,
    IntersectionExpert,
    SpaceMismatchError,
    load_policy,
)
from sb3_decil.checkpoint import read_checkpoint, write_checkpoint
from sb3_decil.envs import INTERSECTION_ID
from sb3_decil.errors import DeviceError
from sb3_decil.evaluation import evaluate
from tests.helpers import DISCRETE_POLICIES, POLICY_FACTORIES, RECURRENT_POLICIES, TINY

NAMES = sorted(POLICY_FACTORIES)
EVAL_EPISODES = 100
EVAL_SEED = 10_000
# Measured on this setup (10 demos, seed 0; 100 case-1 episodes from seed 10000; the policies
# of conftest.trained_policy): expert 14.98 +- 0.60, BC 14.50, DeCIL 15.19, NoisyBC 14.38 (the
# lowest), a zero-action policy ~ -0.5.
# A policy passes if it is within MARGIN of the expert measured on the same episodes.
MARGIN = 2.5
ZERO_ACTION_MARGIN = 8.0
"""How far a trained policy's mean return must lie above a zero-action policy's on the same
episodes (measured: the expert 15.5 above it, and every trained policy more than 13)."""


@pytest.fixture(scope="module")
def expert_case1():
    return evaluate(IntersectionExpert(), INTERSECTION_ID, EVAL_EPISODES, seed=EVAL_SEED)


def _tiny(name, env, seed=0):
    return POLICY_FACTORIES[name](
        env.observation_space, env.action_space, hidden_dim=32, n_layers=2, seed=seed
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_learns_intersection_close_to_expert(name, trained_policy, expert_case1):
    policy = trained_policy(name)
    result = evaluate(policy, INTERSECTION_ID, EVAL_EPISODES, seed=EVAL_SEED)
    zero = evaluate(_ZeroPolicy(), INTERSECTION_ID, EVAL_EPISODES, seed=EVAL_SEED)
    assert (result.returns - zero.returns).mean() > ZERO_ACTION_MARGIN, (result, zero)
    assert result.mean >= expert_case1.mean - MARGIN, f"{name} {result} vs expert {expert_case1}"


class _ZeroPolicy:
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.zeros((len(observation), 2), dtype=np.float32), state


@pytest.mark.parametrize("name", NAMES)
def test_predict_single_and_batched(name, trained_policy, intersection_env):
    policy = trained_policy(name)
    obs = np.array([-5.0, 2.0, 3.0, -4.0], dtype=np.float32)
    action, state = policy.predict(obs, deterministic=True)
    assert action.shape == (2,) and action.dtype == np.float32
    assert (state is not None) == (name in RECURRENT_POLICIES)
    batch = np.stack([obs + i for i in range(7)])
    actions, _ = policy.predict(batch, deterministic=True)
    assert actions.shape == (7, 2)
    np.testing.assert_allclose(
        actions[0], action, rtol=1e-5, atol=1e-6
    )  # BLAS may round batches differently
    assert np.all(np.abs(actions) <= 1.0)
    float64_action, _ = policy.predict(obs.astype(np.float64).tolist(), deterministic=True)
    np.testing.assert_array_equal(float64_action, action)


@pytest.mark.parametrize("name", NAMES)
def test_forward_is_sb3s_tensors_in_tensors_out(name, trained_policy):
    policy = trained_policy(name)
    obs = np.random.default_rng(0).uniform(-12, 12, size=(6, 4)).astype(np.float32)
    with torch.no_grad():
        actions = policy(torch.as_tensor(obs, device=policy.device), deterministic=True)
    assert isinstance(actions, torch.Tensor) and actions.shape == (6, 2)
    clipped = np.clip(actions.cpu().numpy(), policy.action_space.low, policy.action_space.high)
    # predict is forward clipped to the bounds (a filter mode's first step is its one-step policy)
    np.testing.assert_allclose(clipped, policy.predict(obs, deterministic=True)[0], atol=1e-6)
    with pytest.raises(ValueError, match=r"forward takes a tensor of shape \(B, 4\), got \(4,\)"):
        policy(torch.zeros(4))
    with pytest.raises(ValueError, match="for one observation or NumPy arrays use predict"):
        policy(obs)


@pytest.mark.parametrize("name", NAMES)
def test_a_read_only_batch_is_predicted_without_a_warning(name, trained_policy):
    policy = trained_policy(name)
    batch = np.random.default_rng(0).uniform(-5, 5, size=(6, 4)).astype(np.float32)
    expected, _ = policy.predict(batch, deterministic=True)
    batch.setflags(write=False)  # as imitation's Transitions arrays are
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        actions, _ = policy.predict(batch, deterministic=True)
    np.testing.assert_array_equal(actions, expected)


@pytest.mark.parametrize("name", NAMES)
def test_strided_views_are_predicted_as_their_copies(name, trained_policy):
    # a reversed view has negative strides, which torch.from_numpy refuses
    policy = trained_policy(name)
    rows = np.random.default_rng(1).uniform(-5, 5, size=(6, 8)).astype(np.float32)
    view = rows[::-2, ::-2]  # (3, 4), negative strides on both axes
    expected, _ = policy.predict(view.copy(), deterministic=True)
    np.testing.assert_array_equal(policy.predict(view, deterministic=True)[0], expected)


def test_a_strided_view_of_a_recurrent_state_is_read_as_its_copy(intersection_env):
    policy = DeCIL(
        intersection_env.observation_space,
        intersection_env.action_space,
        inference="adaptive_filter",
        seed=0,
        **TINY,
    )
    obs = np.random.default_rng(2).uniform(-5, 5, size=(2, 4)).astype(np.float32)
    _, state = policy.predict(obs, deterministic=True)
    reversed_rows = tuple(np.ascontiguousarray(array[::-1])[::-1] for array in state)
    assert any(array.strides[0] < 0 for array in reversed_rows)
    expected, expected_state = policy.predict(obs, state=state, deterministic=True)
    actions, new_state = policy.predict(obs, state=reversed_rows, deterministic=True)
    np.testing.assert_array_equal(actions, expected)
    for mine, theirs in zip(new_state, expected_state, strict=True):
        np.testing.assert_array_equal(mine, theirs)


@pytest.mark.parametrize("name", NAMES)
def test_save_load_gives_bit_identical_actions(name, trained_policy, tmp_path):
    policy = trained_policy(name)
    path = tmp_path / f"{name}.safetensors"
    policy.save(path)
    observations = np.random.default_rng(0).uniform(-12, 12, size=(256, 4)).astype(np.float32)
    expected, _ = policy.predict(observations, deterministic=True)
    for loaded in (type(policy).load(path, device="cpu"), load_policy(path)):
        assert type(loaded) is type(policy)
        assert loaded.hyperparameters == policy.hyperparameters
        actual, _ = loaded.predict(observations, deterministic=True)
        np.testing.assert_array_equal(actual, expected)


@pytest.mark.parametrize("name", NAMES)
def test_same_seed_gives_identical_weights(name, intersection_env, intersection_demos):
    def weights(seed):
        policy = _tiny(name, intersection_env, seed=seed)
        policy.learn_from_demos(intersection_demos, n_epochs=5, batch_size=64)
        return policy.state_dict()

    first, second, other = weights(3), weights(3), weights(4)
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert any(not torch.equal(first[k], other[k]) for k in first)


@pytest.mark.parametrize("name", NAMES)
def test_no_seed_draws_fresh_weights_and_leaves_the_global_generator(name, intersection_env):
    torch.manual_seed(123)
    expected_next = torch.rand(3)
    torch.manual_seed(123)
    first, second = (_tiny(name, intersection_env, seed=None).state_dict() for _ in range(2))
    assert any(not torch.equal(first[k], second[k]) for k in first)
    torch.testing.assert_close(torch.rand(3), expected_next)  # the builds drew nothing from it


@pytest.mark.parametrize("name", NAMES)
def test_training_seed_alone_changes_the_weights(name, intersection_env, intersection_demos):
    """Same initialization, only ``learn_from_demos(seed=)`` varies (batch order, noise)."""

    def weights(train_seed):
        policy = _tiny(name, intersection_env, seed=0)
        policy.learn_from_demos(intersection_demos, n_epochs=3, batch_size=64, seed=train_seed)
        return policy.state_dict()

    first, second, other = weights(11), weights(11), weights(12)
    assert all(torch.equal(first[k], second[k]) for k in first)
    assert any(not torch.equal(first[k], other[k]) for k in first)


class _GoalOnly:
    """Heads to the robot's goal and ignores the human: ``a = (1, -0.1 x2)`` (13.1 on case 1,
    within the return margin of the expert, so the margin alone cannot tell)."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.atleast_2d(observation)
        return np.clip(np.stack([np.ones(len(obs)), -0.1 * obs[:, 1]], 1), -1, 1), state


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_beats_a_goal_only_controller_on_the_same_episodes(name, trained_policy):
    """Paired per episode on the same 200 seeded episodes, the policy out-scores a controller
    that ignores the human. Measured: BC +1.62 (paired SEM 0.20), NoisyBC +1.48 (the lowest),
    the expert +2.09, and BC (4x256) trained on zeroed observations -2.75."""
    policy = trained_policy(name)
    ours = evaluate(policy, INTERSECTION_ID, 200, seed=EVAL_SEED).returns
    goal_only = evaluate(_GoalOnly(), INTERSECTION_ID, 200, seed=EVAL_SEED).returns
    difference = ours - goal_only
    assert difference.mean() > 0, (difference.mean(), difference.std(ddof=1) / np.sqrt(200))


@pytest.mark.parametrize("name", NAMES)
def test_sb3_evaluate_policy_on_dummy_vec_env(name, trained_policy):
    """SB3's own evaluation loop runs every policy, and on the same 8 seeded episodes the
    policy out-scores one that does not move (returns ~ -0.5) by ZERO_ACTION_MARGIN."""

    def episode_returns(policy) -> np.ndarray:
        venv = DummyVecEnv([lambda: Monitor(gym.make(INTERSECTION_ID)) for _ in range(4)])
        venv.seed(0)
        returns, lengths = evaluate_policy(
            policy, venv, n_eval_episodes=8, return_episode_rewards=True
        )
        assert len(returns) == 8 and set(lengths) == {20}
        return np.asarray(returns)

    returns, zero = episode_returns(trained_policy(name)), episode_returns(_ZeroPolicy())
    assert np.all(np.isfinite(returns))
    assert (returns - zero).mean() > ZERO_ACTION_MARGIN, (returns, zero)


@pytest.mark.parametrize("name", NAMES)
def test_training_log_and_validation(name, intersection_env, intersection_demos):
    train, val = intersection_demos.split(val_episodes=2)
    policy = _tiny(name, intersection_env)
    log = policy.learn_from_demos(train, n_epochs=4, batch_size=64, val_demos=val)
    assert [entry["epoch"] for entry in log] == [1, 2, 3, 4]
    assert log[-1]["steps"] == 4 * int(np.ceil(len(train) / 64))
    assert all(np.isfinite(entry["loss"]) for entry in log)
    assert "val_loss" in log[-1] and np.isfinite(log[-1]["val_loss"])


@pytest.mark.parametrize("name", NAMES)
def test_gradient_steps_is_the_exact_budget(name, intersection_env, intersection_demos):
    policy = _tiny(name, intersection_env)
    steps_per_epoch = int(np.ceil(len(intersection_demos) / 64))
    log = policy.learn_from_demos(intersection_demos, batch_size=64, gradient_steps=6)
    assert steps_per_epoch < 6 < 2 * steps_per_epoch  # the second epoch stops part-way
    assert [entry["epoch"] for entry in log] == [1, 2]
    assert [entry["steps"] for entry in log] == [steps_per_epoch, 6]
    with pytest.raises(ValueError, match="n_epochs or gradient_steps, not both"):
        policy.learn_from_demos(intersection_demos, n_epochs=2, gradient_steps=6)
    with pytest.raises(ValueError, match="gradient_steps must be an integer >= 1"):
        policy.learn_from_demos(intersection_demos, gradient_steps=0)


@pytest.mark.parametrize("name", NAMES)
def test_ctrl_c_keeps_the_weights_trained_so_far(name, intersection_env, intersection_demos):
    policy = _tiny(name, intersection_env)

    def interrupt(entry):
        if entry["epoch"] == 3:
            raise KeyboardInterrupt

    with pytest.warns(UserWarning, match="interrupted after 3 of 50 epochs"):
        log = policy.learn_from_demos(
            intersection_demos, n_epochs=50, batch_size=64, callback=interrupt
        )
    assert len(log) == 3
    assert not policy.training
    action, _ = policy.predict(np.zeros(4, dtype=np.float32))
    assert np.all(np.isfinite(action))


@pytest.mark.parametrize("name", NAMES)
def test_bad_observations_raise_clear_errors(name, trained_policy):
    policy = trained_policy(name)
    with pytest.raises(ValueError, match=r"shape \(4,\) or \(n_envs, 4\), got \(3,\)"):
        policy.predict(np.zeros(3, dtype=np.float32))
    with pytest.raises(ValueError, match=r"got \(2, 5\)"):
        policy.predict(np.zeros((2, 5), dtype=np.float32))
    with pytest.raises(ValueError, match="real-valued array, got dtype <U"):
        policy.predict(np.array(["a", "b", "c", "d"]))
    with pytest.raises(ValueError, match="NaN or inf"):
        policy.predict(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="NaN or inf"):
        policy.predict(np.array([[0.0, np.inf, 0.0, 0.0]]))


@pytest.mark.parametrize("name", NAMES)
def test_an_untrained_policy_predicts_with_one_warning(name, intersection_env):
    # as every SB3 policy acts before training (imitation's tutorials evaluate it first)
    policy = _tiny(name, intersection_env)
    with pytest.warns(UserWarning, match="not trained yet: it acts with identity normalizers"):
        action, _ = policy.predict(np.zeros(4, dtype=np.float32), deterministic=True)
    assert action.shape == (2,) and np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per policy
        actions, _ = policy.predict(np.ones((3, 4), dtype=np.float32), deterministic=True)
    assert actions.shape == (3, 2) and not policy.is_fitted


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("bad", [{"batch_size": 0}, {"seed": -1}, {"seed": 1.5}])
def test_a_refused_training_call_leaves_the_policy_untrained(
    name, bad, intersection_env, intersection_demos
):
    policy = _tiny(name, intersection_env)
    before = {key: tensor.clone() for key, tensor in policy.state_dict().items()}
    with pytest.raises(ValueError, match=next(iter(bad))):
        policy.learn_from_demos(intersection_demos, gradient_steps=2, **bad)
    assert not policy.is_fitted
    for key, tensor in policy.state_dict().items():
        assert torch.equal(tensor, before[key]), key


@pytest.mark.parametrize("name", NAMES)
def test_hyperparameters_are_read_only_attributes(name, intersection_env):
    # an assigned copy would change the behaviour behind the settings that save records
    policy = _tiny(name, intersection_env)
    with pytest.raises(AttributeError, match="hidden_dim is a hyperparameter.*build a new"):
        policy.hidden_dim = 64
    assert policy.hidden_dim == policy.hyperparameters.hidden_dim == 32
    with pytest.raises(AttributeError, match="policy.hyperparameters is fixed"):
        policy.hyperparameters = policy.hyperparameters
    policy.note = "other attributes stay writable"


def test_decils_inference_is_switched_with_set_inference_only(intersection_env):
    policy = _tiny("DeCIL", intersection_env)
    with pytest.raises(AttributeError, match="inference is a hyperparameter.*set_inference"):
        policy.inference = "adaptive"
    policy.set_inference("filter")
    assert policy.inference == policy.hyperparameters.inference == "filter"


@pytest.mark.parametrize("name", NAMES)
def test_an_untrained_policy_round_trips_through_a_checkpoint(name, intersection_env, tmp_path):
    # DiffusionPolicy's clamp range and MOReL's threshold are inf until training sets them
    policy = _tiny(name, intersection_env)
    policy.save(tmp_path / "untrained.safetensors")
    loaded = load_policy(tmp_path / "untrained.safetensors")
    for key, tensor in policy.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], tensor, rtol=0, atol=0)


@pytest.mark.parametrize("name", NAMES)
def test_oversized_settings_in_a_checkpoint_are_refused_before_any_network_is_built(
    name, intersection_env, tmp_path
):
    # the layout implied by the file's settings is built on the meta device (no memory): a
    # file of tiny tensors claiming 8 layers of 4096 units must be refused by that comparison,
    # not after allocating the networks for a strict load
    policy = _tiny(name, intersection_env)
    policy.save(tmp_path / "tiny.safetensors")
    tensors, header = read_checkpoint(
        tmp_path / "tiny.safetensors", may_be_infinite=policy.entries_allowed_infinite()
    )
    header["kwargs"].update(hidden_dim=4096, n_layers=8)
    write_checkpoint(tmp_path / "hostile.safetensors", tensors, header, tensors.keys())
    with pytest.raises(CheckpointError, match="tensors differ from what the hyperparameters"):
        load_policy(tmp_path / "hostile.safetensors")


@pytest.mark.parametrize("name", NAMES)
def test_unsupported_spaces_are_refused(name):
    box = spaces.Box(-1, 1, (3,), np.float32)
    if name in DISCRETE_POLICIES:
        assert POLICY_FACTORIES[name](box, spaces.Discrete(3), **TINY).act_dim == 3
    elif name == "DeCIL-joint":
        with pytest.raises(HyperparameterError, match="variant='joint' needs a Box action"):
            POLICY_FACTORIES[name](box, spaces.Discrete(3))
    else:
        with pytest.raises(
            SpaceMismatchError,
            match="only gymnasium.spaces.Box action spaces; got Discrete.*BC, DeCIL or NoisyBC",
        ):
            POLICY_FACTORIES[name](box, spaces.Discrete(3))
    with pytest.raises(SpaceMismatchError, match="MultiDiscrete action spaces are not supported"):
        POLICY_FACTORIES[name](box, spaces.MultiDiscrete([2, 3]))
    with pytest.raises(
        SpaceMismatchError, match="only gymnasium.spaces.Box observation spaces.*FlattenObservation"
    ):
        POLICY_FACTORIES[name](spaces.Dict({"x": box}), box)
    with pytest.raises(SpaceMismatchError, match="1-D Box observation.*FlattenObservation"):
        POLICY_FACTORIES[name](spaces.Box(0, 1, (2, 3), np.float32), box)
    with pytest.raises(SpaceMismatchError, match="1-D Box action.*ActionWrapper") as refused:
        POLICY_FACTORIES[name](box, spaces.Box(0, 1, (2, 3), np.float32))
    assert "FlattenObservation" not in str(refused.value)


@pytest.mark.parametrize("name", NAMES)
def test_device_auto_uses_cpu_without_gpu(name, intersection_env):
    policy = _tiny(name, intersection_env)
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert policy.device.type == expected


def test_asking_for_cuda_without_it_warns_and_uses_the_cpu(intersection_env, monkeypatch, tmp_path):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    spaces_ = (intersection_env.observation_space, intersection_env.action_space)
    with pytest.warns(UserWarning, match="'cuda' asked for, but CUDA is not available"):
        policy = BC(*spaces_, device="cuda", **TINY)
    assert policy.device.type == "cpu"
    policy.save(tmp_path / "bc.safetensors")
    with pytest.warns(UserWarning, match="'cuda:0' asked for"):
        assert load_policy(tmp_path / "bc.safetensors", device="cuda:0").device.type == "cpu"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "auto" and "cpu" are what they say: no warning
        BC(*spaces_, device="auto", **TINY)
        BC(*spaces_, device=torch.device("cpu"), **TINY)


@pytest.mark.parametrize("name", NAMES)
def test_moving_to_an_unreachable_device_raises_device_error(name, intersection_env, monkeypatch):
    policy = _tiny(name, intersection_env).to("cpu")
    obs = intersection_env.observation_space.sample()[None]
    before = policy.predict(obs, deterministic=True)[0]
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for move in (
        lambda: policy.to("cuda"),
        lambda: policy.to(device="cuda:1"),
        lambda: policy.to(torch.device("cuda"), torch.float32),
        lambda: policy.cuda(),
        lambda: policy.cuda(0),
    ):
        with pytest.raises(DeviceError, match="CUDA is not available"):
            move()
    with pytest.raises(DeviceError, match="cannot read"):
        policy.to("bogus")
    assert policy.device.type == "cpu"  # nothing moved
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], before)
    assert policy.to(torch.float32) is policy and policy.to("cpu") is policy
