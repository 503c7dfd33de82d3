"""ONNX export and the torch-free loader: ``policy.export_onnx`` then
:class:`sb3_decil.deploy.OnnxPolicy` act as the policy's own ``predict``, for every policy of the
shared harness (``tests.helpers.POLICY_FACTORIES``) and every DeCIL inference mode."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_decil import BC, DeCIL, Demos, DiffusionPolicy, NoisyBC, RecurrentBC, load_policy
from sb3_decil.envs import INTERSECTION_ID
from sb3_decil.errors import (
    CheckpointError,
    ExportError,
    MethodOutputError,
    OnnxModelError,
    SaveError,
)
from sb3_decil.smoothing import ObservationEMA
from tests.helpers import DISCRETE_POLICIES, POLICY_FACTORIES, TINY

onnx = pytest.importorskip("onnx")
onnxruntime = pytest.importorskip("onnxruntime")
from sb3_decil.deploy import OnnxPolicy  # noqa: E402  (after the skip: needs onnxruntime)

OBS_DIM, ACT_DIM = 4, 2
OBSERVATION_SPACE = spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
ACTION_SPACE = spaces.Box(-0.1, 0.1, (ACT_DIM,), np.float32)
"""Bounds inside the demos' actions (uniform in [-1, 1]): some actions are clipped."""
TOLERANCE = {"rtol": 0, "atol": 1e-5}
RECURRENT = {"DeCIL-filter", "DeCIL-adaptive", "RecurrentBC", "RecurrentBC-window1"}
CASES = {
    **POLICY_FACTORIES,
    "DeCIL-filter": lambda o, a, **kw: DeCIL(o, a, inference="filter", **kw),
    "DeCIL-joint-adaptive": lambda o, a, **kw: DeCIL(
        o, a, variant="joint", inference="adaptive_filter", **kw
    ),
    "RecurrentBC-window1": lambda o, a, **kw: RecurrentBC(o, a, window=1, **kw),
    "DiffusionPolicy-unclipped": lambda o, a, **kw: DiffusionPolicy(o, a, clip_margin=None, **kw),
}
RECURRENT |= {"DeCIL-joint-adaptive"}


def random_demos(action_space: spaces.Space, n: int = 60, seed: int = 0) -> Demos:
    """Three episodes of a random walk in 4-D (offset and scaled, so normalizing matters)."""
    rng = np.random.default_rng(seed)
    states = np.cumsum(rng.normal(0, 0.3, (n + 1, OBS_DIM)), axis=0) * [1, 2, 5, 0.5] + [
        3,
        -1,
        0,
        8,
    ]
    if isinstance(action_space, spaces.Discrete):
        actions = rng.integers(action_space.start, action_space.start + action_space.n, n)
    else:
        actions = rng.uniform(-1, 1, (n, ACT_DIM))
    return Demos.from_arrays(
        states[:-1].astype(np.float32),
        actions.astype(np.float32 if actions.dtype.kind == "f" else np.int64),
        states[1:].astype(np.float32),
        episode_index=np.repeat(np.arange(3), n // 3),
    )


def trained(name: str, action_space: spaces.Space = ACTION_SPACE) -> object:
    """The named policy, 2x16 networks, its normalizers fitted and a few gradient steps taken
    (MOReL: normalizers only; its PPO run is not needed to trace its actor)."""
    policy = CASES[name](OBSERVATION_SPACE, action_space, **TINY, seed=0)
    demos = random_demos(action_space)
    if name == "MOReL":
        policy.fit_normalizers(demos)
    else:
        policy.learn_from_demos(demos, gradient_steps=3, batch_size=20)
    return policy


def observations(n: int, seed: int = 1) -> np.ndarray:
    """Float64 observations (what envs return) around and beyond the demos' range."""
    rng = np.random.default_rng(seed)
    return rng.normal([3, -1, 0, 8], [4, 8, 20, 2], (n, OBS_DIM))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """``exported(name, action_space)`` -> (the policy, its OnnxPolicy), each exported once."""
    cache: dict = {}
    folder = tmp_path_factory.mktemp("onnx")

    def get(name: str, action_space: spaces.Space = ACTION_SPACE):
        key = (name, str(action_space))
        if key not in cache:
            policy = trained(name, action_space)
            path = folder / f"{name}-{len(cache)}.onnx"
            policy.export_onnx(path)
            cache[key] = (policy, OnnxPolicy(path, seed=0), path)
        return cache[key][:2]

    return get


def episode_inputs(n_envs: int = 3, steps: int = 12, seed: int = 2):
    """Noisy observations of random walks of ``n_envs`` envs and their ``episode_start`` flags,
    step by step: every env starts at step 0, some restart later, one mid-batch at step 5."""
    rng = np.random.default_rng(seed)
    truth, inputs = observations(n_envs, seed), []
    for step in range(steps):
        truth = truth + rng.normal(0, 0.3, truth.shape)
        starts = rng.random(n_envs) < 0.2 if step else np.ones(n_envs, bool)
        if step == 5:
            starts = np.array([False, True, False])
        inputs.append((truth + rng.normal(0, 0.5, truth.shape), starts))
    return inputs


def run_episodes(policy, inputs):
    """(actions, state) of ``policy`` at each step of ``inputs``, the state carried along."""
    state, record = None, []
    for obs, starts in inputs:
        actions, state = policy.predict(obs, state, starts, deterministic=True)
        record.append((actions, state))
    return record


@pytest.mark.parametrize("name", sorted(CASES))
def test_exported_actions_agree_with_predict_on_random_observations(name, exported):
    policy, deployed = exported(name)
    batch = observations(7)
    native, _ = policy.predict(batch, deterministic=True)
    onnx_actions, state = deployed.predict(batch, deterministic=True)
    assert onnx_actions.shape == native.shape == (7, ACT_DIM) and onnx_actions.dtype == np.float32
    np.testing.assert_allclose(onnx_actions, native, **TOLERANCE)
    if name != "MOReL":  # (its untrained PPO actor's actions are ~0)
        assert (np.abs(native) == np.float32(0.1)).any()  # some actions are clipped
    one, one_state = deployed.predict(batch[0])
    assert one.shape == (ACT_DIM,)
    np.testing.assert_allclose(one, policy.predict(batch[0], deterministic=True)[0], **TOLERANCE)
    assert deployed.is_recurrent == (name in RECURRENT) == (state is not None)
    assert deployed.info.policy_class == policy.registry_name


@pytest.mark.parametrize("name", sorted(RECURRENT))
def test_recurrent_exports_carry_their_state_along_noisy_episodes_with_restarts(name, exported):
    policy, deployed = exported(name)
    inputs = episode_inputs()
    native, ours = run_episodes(policy, inputs), run_episodes(deployed, inputs)
    for (native_actions, native_state), (onnx_actions, onnx_state) in zip(
        native, ours, strict=True
    ):
        np.testing.assert_allclose(onnx_actions, native_actions, **TOLERANCE)
        assert len(onnx_state) == len(native_state)
        for ours_array, native_array in zip(onnx_state, native_state, strict=True):
            assert ours_array.shape == native_array.shape
            np.testing.assert_allclose(ours_array, native_array, rtol=1e-5, atol=1e-5)
    if name != "RecurrentBC-window1":  # the state matters: restarting every step differs
        restarted = [deployed.predict(obs)[0] for obs, _ in inputs]
        assert not np.allclose(np.stack(restarted), np.stack([a for a, _ in ours]), atol=1e-4)


def test_a_native_state_continues_in_the_export_and_back(exported):
    policy, deployed = exported("DeCIL-adaptive")
    first, second = observations(2, 5), observations(2, 6)
    _, state = policy.predict(first)
    np.testing.assert_allclose(
        deployed.predict(second, state)[0], policy.predict(second, state)[0], **TOLERANCE
    )
    _, onnx_state = deployed.predict(first)
    np.testing.assert_allclose(
        policy.predict(second, onnx_state)[0], policy.predict(second, state)[0], **TOLERANCE
    )


DISCRETE = spaces.Discrete(3, start=1)


@pytest.mark.parametrize(
    "name", [*DISCRETE_POLICIES, "DeCIL-filter"], ids=lambda name: f"{name}-discrete"
)
def test_discrete_exports_give_the_argmax_and_sample_from_the_logits(name, exported):
    policy, deployed = exported(name, DISCRETE)
    batch = observations(40)
    native, _ = policy.predict(batch, deterministic=True)
    ours, _ = deployed.predict(batch)
    assert ours.dtype == np.int64 and ours.shape == (40,)
    np.testing.assert_array_equal(ours, native)
    assert deployed.predict(batch[0])[0].shape == ()
    if name in ("DeCIL-filter", "DeCIL-adaptive"):
        return
    obs = np.repeat(batch[:1], 3000, axis=0)
    sampled, _ = deployed.predict(obs, deterministic=False)
    native_sampled, _ = policy.predict(obs, deterministic=False)
    ours_freq = np.bincount(sampled - 1, minlength=3) / len(obs)
    native_freq = np.bincount(native_sampled - 1, minlength=3) / len(obs)
    np.testing.assert_allclose(ours_freq, native_freq, atol=0.05)
    assert ours_freq.max() < 0.999  # a sample, not the argmax


def test_diffusion_noise_is_an_input_fixed_when_deterministic(exported):
    policy, deployed = exported("DiffusionPolicy")
    batch = observations(5)
    first, _ = deployed.predict(batch, deterministic=False)
    second, _ = deployed.predict(batch, deterministic=False)
    assert not np.allclose(first, second)
    np.testing.assert_allclose(
        deployed.predict(batch)[0], policy.predict(batch, deterministic=True)[0], **TOLERANCE
    )


def test_evaluate_policy_runs_an_onnx_policy_as_it_runs_the_policy(exported):
    policy, deployed = exported("DeCIL-adaptive")
    results = []
    for model in (policy, deployed):
        venv = DummyVecEnv([lambda: Monitor(gym.make(INTERSECTION_ID))] * 2)
        venv.seed(7)
        results.append(evaluate_policy(model, venv, n_eval_episodes=4, return_episode_rewards=True))
    np.testing.assert_allclose(results[1][0], results[0][0], atol=1e-3)
    assert results[1][1] == results[0][1]


def test_exports_are_deterministic_and_carry_their_metadata(tmp_path):
    policy = trained("DeCIL-adaptive")
    policy.export_onnx(tmp_path / "a.onnx")
    policy.export_onnx(tmp_path / "b.onnx")
    assert (tmp_path / "a.onnx").read_bytes() == (tmp_path / "b.onnx").read_bytes()
    props = {p.key: p.value for p in onnx.load(tmp_path / "a.onnx").metadata_props}
    assert props["sb3_decil.class"] == "sb3_decil.DeCIL"
    assert props["sb3_decil.inference"] == "adaptive_filter"
    deployed = OnnxPolicy(tmp_path / "a.onnx")
    assert [a.name for a in deployed.info.layout.state][0] == "estimate"
    assert deployed.observation_space == policy.observation_space
    assert deployed.action_space == policy.action_space
    assert deployed.info.hyperparameters == policy.hyperparameters.to_dict()


def test_a_failed_export_raises_export_error_and_keeps_the_previous_file(tmp_path, monkeypatch):
    policy = BC(OBSERVATION_SPACE, ACTION_SPACE, **TINY, seed=0)
    policy.fit_normalizers(random_demos(ACTION_SPACE))
    path = tmp_path / "policy.onnx"
    path.write_bytes(b"previous")

    def untraceable(obs):
        if torch.jit.is_tracing():  # as an op the exporter cannot convert fails
            raise RuntimeError("unsupported operator")
        return obs[:, :ACT_DIM]

    monkeypatch.setattr(policy, "_act", untraceable)
    with pytest.raises(ExportError, match="BC could not be exported"):
        policy.export_onnx(path)
    assert path.read_bytes() == b"previous"


@pytest.mark.parametrize("wrong", ["one column", "one row", "flat"])
def test_act_output_of_the_wrong_shape_is_named_by_predict_and_export(tmp_path, wrong):
    """A method whose _act returns anything but (B, act_dim) gets MethodOutputError: (B, 1)
    would otherwise broadcast through the unnormalizer into plausible actions."""
    policy = BC(OBSERVATION_SPACE, ACTION_SPACE, **TINY, seed=0)
    policy.fit_normalizers(random_demos(ACTION_SPACE))
    act = policy._act
    wrong_act = {
        "one column": lambda obs: act(obs)[:, :1],
        "one row": lambda obs: act(obs)[:1],
        "flat": lambda obs: act(obs)[:, 0],
    }[wrong]
    policy._act = wrong_act
    with pytest.raises(MethodOutputError, match=r"BC._act must return .* \(3, 2\)"):
        policy.predict(observations(3))
    path = tmp_path / "policy.onnx"
    with pytest.raises(MethodOutputError, match=r"BC._act must return"):
        policy.export_onnx(path)
    assert not path.exists()
    del policy._act  # the class's own _act again
    assert policy.predict(observations(3))[0].shape == (3, ACT_DIM)


def test_export_without_onnx_names_the_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "onnx", None)
    with pytest.raises(ImportError, match=r"\[export\]"):
        BC(OBSERVATION_SPACE, ACTION_SPACE, **TINY).export_onnx(tmp_path / "x.onnx")


def _plain_onnx_model() -> bytes:
    """A valid ONNX model (identity on a (batch, 4) input) without sb3_decil's metadata."""
    helper = onnx.helper
    info = helper.make_tensor_value_info
    graph = helper.make_graph(
        [helper.make_node("Identity", ["observation"], ["actions"])],
        "plain",
        [info("observation", onnx.TensorProto.FLOAT, ["batch", 4])],
        [info("actions", onnx.TensorProto.FLOAT, ["batch", 4])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    return model.SerializeToString()


def test_files_that_are_not_our_exports_get_onnx_model_error(tmp_path):
    bad = tmp_path / "bad.onnx"
    for content in (b"", b"not an onnx model at all", b"\x08\x07" + bytes(range(256)) * 4):
        bad.write_bytes(content)
        with pytest.raises(OnnxModelError, match="not a valid ONNX model"):
            OnnxPolicy(bad)
    bad.write_bytes(_plain_onnx_model())
    with pytest.raises(OnnxModelError, match="not one exported by sb3_decil"):
        OnnxPolicy(bad)
    good = tmp_path / "good.onnx"
    trained("DeCIL-filter").export_onnx(good)
    tampering = {
        "sb3_decil.format": ("99", "export format '99'"),
        "sb3_decil.state": ('[{"name": "other", "shape": [4]}]', "inputs"),
        "sb3_decil.inference": ("one_step", "does not match its state layout"),
        "sb3_decil.observation_space": ('{"type": "Box"}', "invalid space"),
        "sb3_decil.noise": ("[1, NaN]", "finite numbers"),
        "sb3_decil.hyperparameters": ("{", "not JSON"),
    }
    for key, (value, message) in tampering.items():
        model = onnx.load(good)
        for prop in model.metadata_props:
            if prop.key == key:
                prop.value = value
        onnx.save(model, bad)
        with pytest.raises(OnnxModelError, match=message):
            OnnxPolicy(bad)


def test_paths_that_are_not_export_files_are_refused_before_they_are_opened(tmp_path):
    fifo = tmp_path / "pipe.onnx"
    os.mkfifo(fifo)  # opening it for reading would block
    (tmp_path / "folder.onnx").mkdir()
    refused = {
        fifo: "it is a FIFO",
        tmp_path / "folder.onnx": "it is a folder",
        tmp_path / "missing.onnx": "no ONNX model at",
        Path("/dev/zero"): "it is a character device",  # a read would never end
    }
    for path, message in refused.items():
        with pytest.raises(OnnxModelError, match=message):
            OnnxPolicy(path)
    policy = trained("DeCIL-filter")
    policy.save(tmp_path / "policy.safetensors")
    with pytest.raises(OnnxModelError, match="is a policy checkpoint.*load_policy"):
        OnnxPolicy(tmp_path / "policy.safetensors")
    policy.export_onnx(tmp_path / "policy.onnx")
    with pytest.raises(CheckpointError, match="looks like an ONNX model.*OnnxPolicy"):
        load_policy(tmp_path / "policy.onnx")


def test_session_arguments_are_checked_and_providers_are_a_preference_list(tmp_path):
    path = tmp_path / "policy.onnx"
    policy = trained("BC")
    policy.export_onnx(path)
    bad = {
        "threads": (("2", 0, -1, 2.5, True), ValueError, "threads must be an int >= 1"),
        "seed": (("abc", -1, 1.5), ValueError, "seed must be None or an int >= 0"),
        "providers": (("CPUExecutionProvider", [1]), TypeError, "a list or tuple of onnxruntime"),
    }
    for argument, (values, error, message) in bad.items():
        for value in values:
            with pytest.raises(error, match=message):
                OnnxPolicy(path, **{argument: value})
    with pytest.raises(ValueError, match="unknown onnxruntime providers"):
        OnnxPolicy(path, providers=["CPU"])
    unavailable = [
        name
        for name in onnxruntime.get_all_providers()
        if name not in onnxruntime.get_available_providers()
    ]
    with pytest.raises(ValueError, match="none of the providers"):
        OnnxPolicy(path, providers=unavailable[:1])
    obs = np.random.default_rng(0).normal(size=(4, policy.obs_dim)).astype(np.float32)
    preferred = OnnxPolicy(path, providers=[*unavailable[:1], "CPUExecutionProvider"], threads=2)
    np.testing.assert_array_equal(preferred.predict(obs)[0], OnnxPolicy(path).predict(obs)[0])


def test_the_loader_refuses_a_negative_variance_in_the_state_as_predict_does(exported):
    policy, deployed = exported("DeCIL-adaptive")
    obs = np.zeros((2, OBS_DIM), np.float32)
    _, state = deployed.predict(obs)
    assert [a.nonnegative for a in deployed.info.layout.state] == [
        False,
        False,
        False,
        True,
        True,
        True,
    ]
    negative = (*state[:3], state[3] - 1, *state[4:])
    for predictor in (policy, deployed):
        with pytest.raises(ValueError, match="state array noise_var holds variances or counts"):
            predictor.predict(obs, negative)


def test_bad_inputs_get_the_errors_predict_gives(exported):
    policy, deployed = exported("DeCIL-filter")
    for bad in (np.zeros(3), np.zeros((2, 5)), np.array(["a"] * 4), [np.nan, 0, 0, 0]):
        with pytest.raises(ValueError) as native:
            policy.predict(bad)
        with pytest.raises(ValueError) as ours:
            deployed.predict(bad)
        assert str(ours.value) == str(native.value)
    _, state = deployed.predict(np.zeros((2, OBS_DIM)))
    with pytest.raises(ValueError, match="shape"):
        deployed.predict(np.zeros((3, OBS_DIM)), state)
    with pytest.raises(ValueError, match="episode_start"):
        deployed.predict(np.zeros((2, OBS_DIM)), state, episode_start=[2, 0])


BLOCKER = """
import importlib.abc, sys

class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in ("torch", "stable_baselines3"):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
        return None

sys.meta_path.insert(0, Blocker())
"""


def test_the_loader_predicts_where_torch_and_sb3_cannot_be_imported(tmp_path, exported):
    policy, _ = exported("DeCIL-adaptive")
    path = tmp_path / "decil.onnx"
    policy.export_onnx(path)
    batch = observations(3)
    np.save(tmp_path / "obs.npy", batch)
    code = BLOCKER + textwrap.dedent(
        f"""
        import numpy as np
        from sb3_decil.deploy import OnnxPolicy

        policy = OnnxPolicy({str(path)!r})
        obs = np.load({str(tmp_path / "obs.npy")!r})
        actions, state = policy.predict(obs)
        actions, state = policy.predict(obs, state, [False, True, False])
        np.save({str(tmp_path / "actions.npy")!r}, actions)
        print(sorted(m for m in ("torch", "stable_baselines3") if m in sys.modules))
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=Path(__file__).parents[1]
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "[]"
    _, state = policy.predict(batch)
    expected, _ = policy.predict(batch, state, [False, True, False])
    np.testing.assert_allclose(np.load(tmp_path / "actions.npy"), expected, **TOLERANCE)


def test_noisy_bc_export_ignores_training_noise(exported):
    policy, deployed = exported("NoisyBC")
    assert isinstance(policy, NoisyBC)
    batch = observations(4)
    np.testing.assert_array_equal(deployed.predict(batch)[0], deployed.predict(batch)[0])


def test_an_export_to_a_path_under_tilde_lands_in_the_home_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    policy = trained("BC")
    policy.export_onnx("~/bc.onnx")
    assert [p.name for p in tmp_path.iterdir()] == ["bc.onnx"]
    obs = observations(4)
    np.testing.assert_allclose(
        OnnxPolicy("~/bc.onnx").predict(obs)[0], policy.predict(obs)[0], **TOLERANCE
    )


def test_an_export_never_replaces_a_checkpoint_nor_a_save_an_export(tmp_path):
    """A typo in a name must not destroy a trained policy: each writer refuses the other's
    file (by content, whatever its name) and the other's suffix."""
    policy = trained("BC")
    checkpoint, export = tmp_path / "policy.safetensors", tmp_path / "policy.onnx"
    policy.save(checkpoint)
    policy.export_onnx(export)
    saved, exported = checkpoint.read_bytes(), export.read_bytes()
    renamed_checkpoint, renamed_export = tmp_path / "weights.bin", tmp_path / "graph.bin"
    renamed_checkpoint.write_bytes(saved)
    renamed_export.write_bytes(exported)
    for target in (checkpoint, renamed_checkpoint):
        with pytest.raises(ExportError, match="holds a checkpoint, which an export never"):
            policy.export_onnx(target)
    for target in (export, renamed_export, tmp_path / "new.onnx"):
        with pytest.raises(SaveError, match="holds an ONNX export, which a checkpoint never"):
            policy.save(target)
    assert checkpoint.read_bytes() == renamed_checkpoint.read_bytes() == saved
    assert export.read_bytes() == renamed_export.read_bytes() == exported
    assert not (tmp_path / "new.onnx").exists()
    policy.save(checkpoint)  # each writer still replaces its own kind
    policy.export_onnx(export)


def test_a_moving_average_around_an_export_acts_as_around_its_policy(exported):
    """The deploy guide's ObservationEMA(OnnxPolicy(path), alpha), along noisy episodes."""
    policy, onnx_policy = exported("BC")
    native, deployed = ObservationEMA(policy, 0.5), ObservationEMA(onnx_policy, 0.5)
    native_state = deployed_state = None
    for obs, starts in episode_inputs():
        expected, native_state = native.predict(obs, native_state, starts)
        actions, deployed_state = deployed.predict(obs, deployed_state, starts)
        np.testing.assert_allclose(actions, expected, **TOLERANCE)
