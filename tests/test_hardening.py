"""Hostile checkpoints, fuzzed inputs and killed saves (generators in benchmarks/hardening.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks import hardening
from sb3_decil import CheckpointError, DeCIL, DiffusionPolicy, HyperparameterError, load_policy
from tests.helpers import box_space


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
