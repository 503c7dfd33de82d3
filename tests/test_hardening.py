"""Hostile checkpoints, fuzzed inputs and killed saves (generators in benchmarks/hardening.py)."""

from __future__ import annotations

import os
import threading
import warnings
import zipfile

import numpy as np
import pytest
import torch
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks import hardening
from sb3_decil import (
    BC,
    CheckpointError,
    DeCIL,
    Demos,
    DemosError,
    DiffusionPolicy,
    HyperparameterError,
    SpaceMismatchError,
    load_policy,
)
from sb3_decil.checkpoint import non_finite_entry
from sb3_decil.errors import EnvError, SaveError
from sb3_decil.evaluation import evaluate, evaluate_under_noise
from sb3_decil.files import UnreadableFileError, open_regular_file
from sb3_decil.training import interrupts_propagate, stop_on_interrupt, train
from tests.helpers import box_space, random_batch


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    return hardening.trained_bc(tmp_path_factory.mktemp("valid") / "bc.safetensors")


UNREADABLE = r"not a readable sb3_decil checkpoint \(corrupt, truncated or another format\)"
LAYOUT = "tensors differ from what the hyperparameters imply"
SPACE_NOT_OBJECT = r"\(spaces\).*a space must be a JSON object"
VERSION = r"format version {}.*reads version 2"
REASONS = {
    "pickle payload": UNREADABLE,
    "torch.save pickle": "it is a zip archive",
    "random bytes": UNREADABLE,
    "truncated": UNREADABLE,
    "lying header offsets": UNREADABLE,
    "huge declared tensor": UNREADABLE,
    "5000 tensor entries": "declares 5000 tensors",
    "hidden_dim 12000": LAYOUT,
    "n_layers 1e6": r"n_layers must be in \[1, 64\]",
    "unknown kwarg": r"unknown hyperparameter\(s\) \['payload'\]",
    "NaN hyperparameter": "learning_rate must be finite",
    "DiffusionPolicy n_diffusion_steps 1e8": "n_diffusion_steps must be in",
    "DiffusionPolicy n_inference_steps 1e7": "n_inference_steps must be in",
    "int64 tensors": LAYOUT,
    "NaN weights": "non-finite values",
    "zero normalizer scale": "normalizer scale is <= 0",
    "infinite normalizer mean": "non-finite values.*obs_normalizer.mean",
    "bit flip in a weight": "do not match their checksum",
    "class list": r"unknown policy class \['BC'\]",
    "class int": "unknown policy class 3",
    "class missing": "unknown policy class None",
    "class unknown": "unknown policy class 'GAIL'",
    "class long": r"unknown policy class 'X+\.\.\.",
    "observation_space string": SPACE_NOT_OBJECT,
    "observation_space list": SPACE_NOT_OBJECT,
    "observation_space int": SPACE_NOT_OBJECT,
    "observation_space int64 inf bounds": "space dtype must be one of",
    "observation_space huge shape": "space shape must be a short list of positive ints",
    "observation_space low > high": "space has low > high",
    "observation_space null": SPACE_NOT_OBJECT,
    "kwargs a list": r"no hyperparameter object \(kwargs\)",
    "env_id int": r"\(env id\).*not a registered env id \(no ':'\): 5",
    "env_id empty": r"\(env id\).*not a registered env id \(no ':'\): ''",
    "env_id long": r"\(env id\).*not a registered env id \(no ':'\): 'X+\.\.\.",
    "metadata checksum deleted": "no 'sha256' checksum",
    "tensor checksum deleted": "no 'tensor_sha256' checksum",
    "bounds changed after sealing": "metadata does not match its checksum",
    "format 1 claimed with a metadata checksum": "a format-1 file cannot carry a metadata",
    "env_id module": r"\(env id\).*not a registered env id \(no ':'\): 'evilmod:Foo-v0'",
    "format_version true": VERSION.format(r"True \(not an integer\)"),
    "format_version 1.0": VERSION.format(r"1\.0 \(not an integer\)"),
    'format_version "1"': VERSION.format(r"'1' \(not an integer\)"),
    "format_version 999": VERSION.format("999;"),
    "wrong tensor shapes": LAYOUT,
    "missing tensor": LAYOUT,
}
"""Each hostile file of benchmarks/hardening.py and the reason its refusal must name."""


def test_every_hostile_checkpoint_is_refused_for_its_reason_in_bounded_memory(valid, tmp_path):
    files = hardening.hostile_checkpoints(valid, tmp_path / "hostile")
    assert sorted(files) == sorted(REASONS)  # a new hostile file needs its reason here
    for name, path in files.items():
        with pytest.raises(CheckpointError, match=REASONS[name]) as caught:
            load_policy(path, device="cpu")
        assert len(str(caught.value)) < 600, name
    marker = tmp_path / "payload_ran"
    measured = hardening.load_in_subprocess(valid, files, marker)
    assert not marker.exists(), "a pickle payload ran"
    # (the load times are measured by python -m benchmarks.hardening)
    for name, result in measured["results"].items():
        assert result["outcome"] == "CheckpointError", (name, result)
        assert result["rss_mb"] < 200, (name, result)


def test_fuzzed_predict_inputs_give_finite_actions_or_value_errors(valid):
    counts = hardening.fuzz_predict(load_policy(valid, device="cpu"), 300, seed=1)
    assert counts["other"] == 0 and counts["finite actions"] > 20 and counts["ValueError"] > 100


def test_a_value_beyond_float32_is_refused_not_turned_into_nan(valid):
    policy = load_policy(valid, device="cpu")
    with pytest.raises(ValueError, match="beyond float32's range"):
        policy.predict(np.array([1e39, 0, 0, 0]))


@pytest.mark.slow
def test_saves_killed_at_random_moments_leave_a_loadable_file_and_no_temp_file(valid, tmp_path):
    counts = hardening.kill_during_save(valid, tmp_path, n=10, seed=3)
    assert counts == {"kills": 10, "loadable after kill": 10, "clean after next save": 10}


number = st.one_of(
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
    st.builds(np.float32, st.floats(width=32)),
    st.builds(np.int64, st.integers(-(2**62), 2**62)),
)


@settings(max_examples=150, deadline=None)
@given(field=st.sampled_from(DeCIL.Hyperparameters.names()), value=number)
def test_any_decil_hyperparameter_value_builds_a_valid_policy_or_raises_the_named_error(
    field, value
):
    try:
        policy = DeCIL(
            box_space(3),
            box_space(2),
            **{field: value, "hidden_dim": 4, "n_layers": 1} | ({field: value}),
        )
    except HyperparameterError:
        return
    stored = getattr(policy, field)
    assert stored is None or isinstance(stored, bool | int | float | str)
    if isinstance(stored, float):
        assert np.isfinite(stored)


@settings(max_examples=60, deadline=None)
@given(steps=number, inference=number)
def test_any_diffusion_step_counts(steps, inference):
    try:
        policy = DiffusionPolicy(
            box_space(3),
            box_space(2),
            hidden_dim=4,
            n_layers=1,
            n_diffusion_steps=steps,
            n_inference_steps=inference,
        )
    except HyperparameterError:
        return
    assert 1 <= policy.n_inference_steps <= policy.n_diffusion_steps <= 100_000


# Issue 33 (hardening 2): one test per class the independent probe found; the benchmark's
# probe classes (tests/benchmarks/test_hardening_probes.py) cover each class at volume.


def _tiny_demos(n: int = 32) -> Demos:
    rng = np.random.default_rng(0)
    return Demos.from_arrays(
        rng.normal(size=(n, 4)), rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 4))
    )


def test_a_fifo_is_refused_before_it_is_opened_and_a_save_never_replaces_it(valid, tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    results = {}

    def read_all() -> None:
        for name, read in (("policy", load_policy), ("demos", Demos.load)):
            try:
                read(fifo)
            except (CheckpointError, DemosError) as error:
                results[name] = str(error)

    reader = threading.Thread(target=read_all, daemon=True)
    reader.start()
    reader.join(timeout=10)
    assert not reader.is_alive(), "reading a FIFO blocked"
    assert "FIFO" in results["policy"] and "FIFO" in results["demos"]
    with pytest.raises(SaveError, match="FIFO"):
        load_policy(valid).save(fifo)
    assert fifo.is_fifo()


def test_dev_zero_and_dev_null_are_refused_and_dev_null_is_not_replaced(valid, tmp_path):
    link = tmp_path / "zero.npz"
    link.symlink_to("/dev/zero")
    with pytest.raises(DemosError, match="character device"):
        Demos.load(link)
    with pytest.raises(CheckpointError, match="character device"):
        load_policy(link)
    before = os.stat("/dev/null")
    with pytest.raises(SaveError, match="never replaces"):
        load_policy(valid).save("/dev/null")
    after = os.stat("/dev/null")
    assert (after.st_ino, after.st_mode) == (before.st_ino, before.st_mode)


def test_a_file_replaced_by_a_save_while_it_is_opened_is_read_whole(valid, tmp_path):
    target = tmp_path / "target.safetensors"
    target.write_bytes(valid.read_bytes())
    handle = open_regular_file(target)
    load_policy(valid).save(target)  # a new file renamed over the open one
    with handle:
        assert handle.read() == valid.read_bytes()  # the open file stays the old one
    with pytest.raises(UnreadableFileError, match="no such file"):
        open_regular_file(tmp_path / "missing")


def test_long_file_names_save_up_to_the_limit_and_are_named_errors_beyond(valid, tmp_path):
    policy = load_policy(valid)
    long_name = tmp_path / ("p" * 240 + ".safetensors")  # its temp file's name must fit too
    policy.save(long_name)
    assert load_policy(long_name).obs_dim == policy.obs_dim
    too_long = tmp_path / ("p" * 300)
    with pytest.raises(SaveError, match="cannot save"):
        policy.save(too_long)
    with pytest.raises(CheckpointError, match="cannot read"):
        load_policy(too_long)
    with pytest.raises(DemosError, match="could not read demos"):
        Demos.load(too_long)


def test_metadata_nested_200000_deep_is_a_checkpoint_error(valid, tmp_path):
    meta_text = '{"deep": ' + "[" * 200_000 + "]" * 200_000 + ', "format_version": 2}'
    path = hardening._raw_checkpoint(tmp_path / "deep.safetensors", meta_text, valid)
    with pytest.raises(CheckpointError, match="nested too deeply|nests deeper"):
        load_policy(path)


def test_400_digit_numbers_are_hyperparameter_errors_in_files_and_constructors(valid, tmp_path):
    meta_text = hardening.read_checkpoint(valid)[1]
    meta_text["kwargs"]["learning_rate"] = 10**400
    path = hardening._raw_checkpoint(
        tmp_path / "digits.safetensors", hardening.json.dumps(meta_text), valid
    )
    with pytest.raises(CheckpointError, match="learning_rate must be finite"):
        load_policy(path)
    with pytest.raises(HyperparameterError, match="learning_rate must be finite"):
        BC(box_space(3), box_space(2), learning_rate=10**400)
    with pytest.raises(HyperparameterError, match="about 5000 digits"):
        BC(box_space(3), box_space(2), hidden_dim=10**5000)


def test_demos_archives_of_other_compressions_or_encrypted_are_demos_errors(tmp_path):
    arrays = {
        k: v for k, v in _tiny_demos().checked().__dict__.items() if isinstance(v, np.ndarray)
    }
    lzma = tmp_path / "lzma.npz"
    with zipfile.ZipFile(lzma, "w", compression=zipfile.ZIP_LZMA) as archive:
        for key, value in arrays.items():
            with archive.open(f"{key}.npy", "w") as member:
                np.lib.format.write_array(member, value)
    with pytest.raises(DemosError, match="compression method 14"):
        Demos.load(lzma)
    plain = tmp_path / "plain.npz"
    np.savez(plain, **arrays)
    encrypted = hardening._zip_patch(
        plain, tmp_path / "enc.npz", {6: b"\x01\x00"}, {8: b"\x01\x00"}
    )
    with pytest.raises(DemosError, match="encrypted"):
        Demos.load(encrypted)
    for name, index in (
        ("uint64", np.full(32, np.iinfo(np.uint64).max, np.uint64)),
        ("timedelta", np.arange(32).astype("m8[s]")),
    ):
        path = tmp_path / f"{name}.npz"
        np.savez(path, **{**arrays, "episode_index": index})
        with pytest.raises(DemosError):
            Demos.load(path)


def test_torch_tensors_with_grad_or_bfloat16_work_in_predict_and_from_arrays(valid):
    policy = load_policy(valid)
    obs = np.random.default_rng(0).normal(size=(3, 4)).astype(np.float32)
    expected = policy.predict(obs, deterministic=True)[0]
    with_grad = torch.tensor(obs, requires_grad=True)
    np.testing.assert_array_equal(policy.predict(with_grad, deterministic=True)[0], expected)
    half = torch.tensor(obs).to(torch.bfloat16)
    exact = policy.predict(half.float().numpy(), deterministic=True)[0]
    np.testing.assert_array_equal(policy.predict(half, deterministic=True)[0], exact)
    demos = Demos.from_arrays(with_grad, torch.zeros(3, 2, dtype=torch.bfloat16), with_grad)
    np.testing.assert_array_equal(demos.observations, obs)


def test_huge_budgets_and_bad_evaluation_arguments_are_named_errors(valid):
    policy = load_policy(valid)
    with pytest.raises(HyperparameterError, match="n_epochs must be an integer >= 1 and <="):
        policy.learn_from_demos(_tiny_demos(), n_epochs=10**30)
    with pytest.raises(EnvError, match="must return a Gymnasium env"):
        evaluate_under_noise(policy, lambda seed: None, levels=[0.0], n_episodes=1)
    with pytest.raises(EnvError, match="must return a Gymnasium env"):
        evaluate(policy, lambda: None, n_episodes=1)
    with pytest.raises(HyperparameterError, match="seed must be an integer"):
        evaluate_under_noise(policy, "Pendulum-v1", levels=[0.0], n_episodes=1, seed=1.5)


def test_one_ctrl_c_stops_a_block_of_trainings_and_propagates_inside_the_cli_block():
    model = torch.nn.Linear(4, 2)
    calls = {"n": 0}

    def loss_fn(batch, generator):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        loss = ((model(batch.obs) - batch.act) ** 2).mean()
        return loss, {"loss": loss}

    def rounds() -> None:
        for _ in range(5):  # DART-like: a training per round
            train(model, loss_fn, [torch.optim.SGD(model.parameters(), lr=0.01)],
                  random_batch(n=64), n_epochs=2, batch_size=32)  # fmt: skip

    with pytest.warns(UserWarning, match="stopped"):
        with stop_on_interrupt(lambda: "stopped"):
            rounds()
    assert calls["n"] == 3  # the later rounds did not run
    calls["n"] = 0
    with pytest.raises(KeyboardInterrupt), interrupts_propagate():
        with stop_on_interrupt(lambda: "stopped"):
            rounds()


def test_hostile_bounds_and_overflowing_weights_never_give_non_finite_actions(valid, tmp_path):
    hostile = spaces.Box(-1.0, 1.0, (2,), np.float64)
    hostile.low = hostile.high = np.full(2, np.inf)  # gymnasium >= 1 builds it, 0.29 refuses
    with pytest.raises(SpaceMismatchError, match="low bound of \\+inf"):
        BC(box_space(4), hostile)
    tensors, meta = hardening.read_checkpoint(valid)
    huge = {k: torch.full_like(v, 3e38) if k.endswith("weight") else v for k, v in tensors.items()}
    policy = load_policy(hardening._seal(valid, tmp_path / "huge.safetensors", {}, huge))
    with pytest.raises(ValueError, match="non-finite"):
        policy.predict(np.ones(4, np.float32))


def test_the_adaptive_filter_stays_finite_for_any_finite_observations():
    policy = DeCIL(box_space(2), box_space(2), hidden_dim=8, n_layers=1, seed=0,
                   inference="adaptive_filter")  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # untrained
        for sequence in ([0.0, 1e30, 1e30, 0.0, 1.0], [1e20, -1e20] * 3):
            state = None
            for k, value in enumerate(sequence):
                actions, state = policy.predict(np.full((1, 2), value, np.float32), state,
                                                np.array([k == 0]))  # fmt: skip
                assert np.isfinite(actions).all() and all(np.isfinite(s).all() for s in state)


def test_the_finiteness_check_finds_the_last_nan_of_a_large_tensor_in_small_memory():
    tensor = torch.zeros(3_000_001)
    assert non_finite_entry({"w": tensor}) is None
    tensor[-1] = float("nan")
    assert non_finite_entry({"w": tensor}) == "w"
    tensor[-1] = float("inf")
    assert non_finite_entry({"w": tensor}, may_be_infinite={"w"}) is None


def test_a_checkpoint_loads_in_about_its_own_size(tmp_path):
    """A 40 MB BC file: loading it raises peak RSS by well under twice its size."""
    path = tmp_path / "big.safetensors"
    BC(box_space(4), spaces.Box(-1.0, 1.0, (2,), np.float32), hidden_dim=3200, n_layers=2).save(
        path
    )
    size_mb = path.stat().st_size / 2**20
    result = hardening.run_probe(hardening.Probe("load", lambda: load_policy(path), (), True))
    assert result["outcome"] == "correct" and result["mb"] < 1.4 * size_mb + 20, (result, size_mb)
