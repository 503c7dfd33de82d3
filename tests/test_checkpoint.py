"""Tests of sb3_decil.checkpoint and the policies' save/load: atomicity, no pickle, clear errors."""

from __future__ import annotations

import json
import os

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium import spaces
from safetensors import safe_open
from safetensors.torch import save_file

from sb3_decil import (
    BC,
    CheckpointError,
    DeCIL,
    Demos,
    SpaceMismatchError,
    __version__,
    checkpoint,
    files,
    load_policy,
)
from sb3_decil.checkpoint import (
    CHECKSUM_KEY,
    FORMAT_VERSION,
    METADATA_KEY,
    metadata_checksum,
    read_checkpoint,
    tensor_checksum,
)
from sb3_decil.errors import DeviceError, SaveError
from sb3_decil.policies import POLICY_CLASSES
from sb3_decil.spaces import space_from_json, spaces_equal
from tests.helpers import rewrite_header

OBS_SPACE = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
ACT_SPACE = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)


def small_demos(seed: int = 0) -> Demos:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(3):
        obs = np.cumsum(rng.normal(size=(9, 3)), axis=0)
        obs[:, 2] = 0.25  # a constant dim, as MetaWorld's padded slots
        episodes.append({"observations": obs, "actions": np.tanh(rng.normal(size=(8, 2)))})
    return Demos.from_episodes(episodes)


def trained_bc(seed: int = 0) -> BC:
    policy = BC(OBS_SPACE, ACT_SPACE, hidden_dim=16, n_layers=2, seed=seed)
    policy.learn_from_demos(small_demos(seed), n_epochs=3)
    return policy


def assert_same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for name in sa:
        assert torch.equal(sa[name].cpu(), sb[name].cpu()), name


def header_of(path) -> dict:
    with safe_open(str(path), framework="pt") as handle:
        return json.loads(handle.metadata()[METADATA_KEY])


# ---------------------------------------------------------------------- crash during a policy save
def _fail_serialization(monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("simulated crash in safetensors.torch.save")

    monkeypatch.setattr(checkpoint, "save_tensors_to_bytes", boom)


def _fail_after_partial_write(monkeypatch):
    # The new bytes are already in the temp file when fsync "crashes", before the rename.
    def boom(fd):
        raise RuntimeError("simulated crash before the rename")

    monkeypatch.setattr(files.os, "fsync", boom)


@pytest.mark.parametrize("crash", [_fail_serialization, _fail_after_partial_write])
def test_crash_during_second_save_keeps_old_checkpoint(tmp_path, monkeypatch, crash):
    path = tmp_path / "policy.safetensors"
    old = BC(OBS_SPACE, ACT_SPACE, hidden_dim=16, n_layers=2, seed=0)
    old.save(path)
    old_bytes = path.read_bytes()

    new = trained_bc(seed=1)
    crash(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        new.save(path)
    monkeypatch.undo()

    assert path.read_bytes() == old_bytes
    assert os.listdir(tmp_path) == ["policy.safetensors"]
    loaded = load_policy(path, device="cpu")
    assert isinstance(loaded, BC)
    assert_same_state(loaded, old)
    assert not bool(loaded.obs_normalizer.fitted)  # the old, untrained policy, not the new one


def test_a_cast_policy_is_refused_by_save_which_keeps_the_previous_file(tmp_path):
    path = tmp_path / "bc.safetensors"
    policy = trained_bc()
    policy.save(path)
    before = path.read_bytes()
    for cast in (torch.nn.Module.double, torch.nn.Module.half):
        cast(policy)
        with pytest.raises(SaveError, match=r"is a F(64|16) tensor.*call policy.float\(\) first"):
            policy.save(path)
        assert path.read_bytes() == before
        policy.float()
    policy.save(path)  # back in float32: what load builds
    obs = np.random.default_rng(0).normal(size=(5, policy.obs_dim)).astype(np.float32)
    expected = policy.predict(obs, deterministic=True)[0]
    np.testing.assert_array_equal(load_policy(path).predict(obs, deterministic=True)[0], expected)


# ---------------------------------------------------------------------- unreadable files
@pytest.fixture
def saved_bc(tmp_path):
    path = tmp_path / "bc.safetensors"
    trained_bc().save(path)
    return path


@pytest.mark.parametrize(
    "reader",
    [read_checkpoint, load_policy, BC.load],
    ids=["read_checkpoint", "load_policy", "BC.load"],
)
def test_missing_file(tmp_path, reader):
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        reader(tmp_path / "missing.safetensors")


@pytest.mark.parametrize(
    "reader", [read_checkpoint, load_policy], ids=["read_checkpoint", "load_policy"]
)
def test_random_bytes(tmp_path, reader):
    path = tmp_path / "random.safetensors"
    path.write_bytes(np.random.default_rng(0).bytes(500))
    with pytest.raises(CheckpointError, match="not a readable sb3_decil checkpoint"):
        reader(path)


@pytest.mark.parametrize(
    "reader", [read_checkpoint, load_policy], ids=["read_checkpoint", "load_policy"]
)
def test_truncated_checkpoint(tmp_path, saved_bc, reader):
    raw = saved_bc.read_bytes()
    path = tmp_path / "truncated.safetensors"
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="corrupt, truncated or another format"):
        reader(path)


def test_demos_file_read_as_a_checkpoint_says_what_it_is(tmp_path):
    path = tmp_path / "demos.npz"
    small_demos().save(path)
    with pytest.raises(
        CheckpointError, match="zip archive .an SB3 model.s save.*demos from Demos.save"
    ):
        load_policy(path)


def test_torch_pickle_file_is_refused(tmp_path):
    path = tmp_path / "model.pt"
    torch.save({"w": torch.zeros(2)}, path)
    with pytest.raises(CheckpointError, match="not a readable sb3_decil checkpoint"):
        load_policy(path)


@pytest.mark.parametrize(
    "reader", [read_checkpoint, load_policy], ids=["read_checkpoint", "load_policy"]
)
def test_safetensors_without_our_metadata(tmp_path, reader):
    path = tmp_path / "plain.safetensors"
    save_file({"weight": torch.ones(2, 2)}, str(path), metadata={"format": "pt"})
    with pytest.raises(
        CheckpointError, match="is a safetensors file but not an sb3_decil checkpoint"
    ):
        reader(path)
    save_file({"weight": torch.ones(2, 2)}, str(path))  # no metadata at all
    with pytest.raises(CheckpointError, match="not an sb3_decil checkpoint"):
        reader(path)


@pytest.mark.parametrize(
    "reader", [read_checkpoint, load_policy], ids=["read_checkpoint", "load_policy"]
)
def test_unsupported_format_version(tmp_path, saved_bc, reader):
    path = tmp_path / "future.safetensors"
    rewrite_header(saved_bc, path, format_version=999)
    with pytest.raises(
        CheckpointError, match=f"format version 999.*reads version {FORMAT_VERSION}"
    ):
        reader(path)
    rewrite_header(saved_bc, path, format_version=None)
    with pytest.raises(CheckpointError, match="format version None"):
        reader(path)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({CHECKSUM_KEY: None}, "no 'sha256' checksum"),
        ({"tensor_sha256": None}, "no 'tensor_sha256' checksum"),
        ({"action_space": "SEE BELOW"}, "metadata does not match its checksum"),
        ({"kwargs": "SEE BELOW"}, "metadata does not match its checksum"),
        ({"format_version": 1}, "a format-1 file cannot carry a metadata checksum"),
    ],
    ids=["checksum deleted", "tensor checksum deleted", "bounds changed", "settings changed",
         "downgraded to format 1"],
)  # fmt: skip
def test_integrity_cannot_be_switched_off_or_bypassed(tmp_path, saved_bc, changes, message):
    # the metadata checksum covers everything in the metadata, bounds and settings included;
    # deleting a checksum or claiming the older format does not turn the checks off
    _, header = read_checkpoint(saved_bc)
    if "action_space" in changes:
        changes = {"action_space": {**header["action_space"], "high": [1e30] * 2}}
    if "kwargs" in changes:
        changes = {"kwargs": {**header["kwargs"], "hidden_dim": 9}}
    rewrite_header(saved_bc, tmp_path / "tampered.safetensors", reseal=False, **changes)
    for reader in (read_checkpoint, load_policy):
        with pytest.raises(CheckpointError, match=message):
            reader(tmp_path / "tampered.safetensors")


def test_a_format_1_file_still_loads_with_its_tensor_checksum(tmp_path, saved_bc):
    tensors, header = read_checkpoint(saved_bc)
    header = {key: value for key, value in header.items() if key != CHECKSUM_KEY}
    header["format_version"] = 1
    save_file(
        tensors, str(tmp_path / "v1.safetensors"), metadata={METADATA_KEY: json.dumps(header)}
    )
    obs = np.zeros((2, 3), np.float32)
    np.testing.assert_array_equal(
        load_policy(tmp_path / "v1.safetensors").predict(obs)[0],
        load_policy(saved_bc).predict(obs)[0],
    )
    tensors["actor.head.bias"] = tensors["actor.head.bias"] + 1
    save_file(
        tensors, str(tmp_path / "v1.safetensors"), metadata={METADATA_KEY: json.dumps(header)}
    )
    with pytest.raises(CheckpointError, match="tensors do not match their checksum"):
        load_policy(tmp_path / "v1.safetensors")


@pytest.mark.parametrize(
    ("metadata", "message"),
    [
        ("{not json", "not a readable sb3_decil checkpoint"),
        ("[1, 2]", "not a JSON object"),
        ("3", "not a JSON object"),
    ],
)
def test_bad_metadata_document(tmp_path, metadata, message):
    path = tmp_path / "bad.safetensors"
    save_file({"weight": torch.ones(2)}, str(path), metadata={METADATA_KEY: metadata})
    with pytest.raises(CheckpointError, match=message):
        load_policy(path)


def test_unknown_class(tmp_path, saved_bc):
    path = tmp_path / "unknown.safetensors"
    rewrite_header(saved_bc, path, **{"class": "GAIL"})
    with pytest.raises(CheckpointError, match="unknown policy class 'GAIL'"):
        load_policy(path)


def test_a_class_of_a_script_loads_by_its_name_where_it_is_imported(tmp_path):
    """A checkpoint saved from a script's class names ``__main__.Name``: in another process,
    where the class comes from a module, ``Name.load`` reads it, and ``load_policy`` says so."""
    path = tmp_path / "script.safetensors"
    in_script = type("ScriptBC", (BC,), {"__module__": "__main__"})
    try:
        policy = in_script(OBS_SPACE, ACT_SPACE, hidden_dim=16, n_layers=2, seed=0)
        policy.learn_from_demos(small_demos(), n_epochs=2)
        policy.save(path)
    finally:
        del POLICY_CLASSES["__main__.ScriptBC"]  # as in a fresh process
    imported = type("ScriptBC", (BC,), {"__module__": "users_package.methods"})
    try:
        loaded = imported.load(path)
        assert type(loaded) is imported
        obs = small_demos(1).observations
        np.testing.assert_array_equal(loaded.predict(obs)[0], policy.predict(obs)[0])
        with pytest.raises(CheckpointError, match=r"load it with ScriptBC.load\(path\)"):
            load_policy(path)
        with pytest.raises(CheckpointError, match="unknown policy class '__main__.ScriptBC'"):
            DeCIL.load(path)  # another class by name: not a match
    finally:
        del POLICY_CLASSES["users_package.methods.ScriptBC"]
    unknown = tmp_path / "unknown-module.safetensors"
    rewrite_header(path, unknown, **{"class": "users_package.methods.GAIL"})
    with pytest.raises(CheckpointError, match="import 'users_package.methods' first"):
        load_policy(unknown)


def test_save_refuses_an_env_id_that_load_would_refuse(tmp_path, saved_bc):
    policy = load_policy(saved_bc)
    policy.env_id = "my_module:my_envs/Reach-v0"
    with pytest.raises(SaveError, match="module:Id form"):
        policy.save(saved_bc)
    load_policy(saved_bc)  # the previous file is intact


def test_invalid_kwargs_or_tensors(tmp_path, saved_bc):
    path = tmp_path / "bad_kwargs.safetensors"
    rewrite_header(saved_bc, path, kwargs={"hidden_dim": 16, "n_layers": 2, "no_such_argument": 1})
    with pytest.raises(CheckpointError, match="does not describe a valid BC"):
        load_policy(path)
    rewrite_header(
        saved_bc, path, kwargs={"hidden_dim": 32, "n_layers": 2}
    )  # weights of another shape
    with pytest.raises(CheckpointError, match="does not describe a valid BC"):
        load_policy(path)
    rewrite_header(saved_bc, path, observation_space=None)
    with pytest.raises(CheckpointError, match="does not describe a valid BC"):
        load_policy(path)


def test_bc_checkpoint_loaded_as_decil(saved_bc):
    with pytest.raises(CheckpointError, match="holds a BC policy, not a DeCIL.*load_policy"):
        DeCIL.load(saved_bc)


# ---------------------------------------------------------------------- spaces
class BoxEnv(gymnasium.Env):
    """A do-nothing env with chosen Box spaces."""

    def __init__(self, obs_dim: int = 3, act_dim: int = 2, act_high: float = 1.0) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
        self.action_space = spaces.Box(-act_high, act_high, shape=(act_dim,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(self.observation_space.shape, dtype=np.float32), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape, dtype=np.float32), 0.0, True, False, {}


def test_load_with_matching_env(saved_bc):
    policy = BC.load(saved_bc, env=BoxEnv(), device="cpu")
    assert isinstance(policy, BC)


def test_load_names_a_wrong_env_or_device(saved_bc):
    with pytest.raises(
        TypeError, match=r"env must be a Gymnasium env .*: pass gym.make\('Box-v0'\)"
    ):
        load_policy(saved_bc, env="Box-v0")
    with pytest.raises(DeviceError, match="unknown device 'bogus'"):
        load_policy(saved_bc, device="bogus")


@pytest.mark.parametrize(
    ("env", "message"),
    [
        (BoxEnv(obs_dim=5), "policy observation space"),
        (BoxEnv(act_dim=3), "policy action space"),
        (BoxEnv(act_high=2.0), "policy action space"),
    ],
    ids=["obs_dim", "act_dim", "act_bounds"],
)
def test_load_with_env_of_other_spaces(saved_bc, env, message):
    with pytest.raises(SpaceMismatchError, match=message):
        load_policy(saved_bc, env=env)


# ---------------------------------------------------------------------- file format
def test_checkpoint_is_safetensors_not_pickle(saved_bc):
    raw = saved_bc.read_bytes()
    assert not raw.startswith(b"PK")  # not a torch.save zip archive
    # A safetensors file is fully explained by: 8-byte header length, JSON header, tensor bytes.
    # (Its first byte is the low byte of the header length, so it may be 0x80 by chance: the
    # layout check below is what rules a pickle out.)
    header_len = int.from_bytes(raw[:8], "little")
    layout = json.loads(raw[8 : 8 + header_len])
    ends = [entry["data_offsets"][1] for key, entry in layout.items() if key != "__metadata__"]
    assert 8 + header_len + max(ends) == len(raw)
    for marker in (b"_rebuild_tensor", b"torch._utils", b"collections\nOrderedDict", b"cnumpy"):
        assert marker not in raw
    if raw[:1] == b"\x80":
        assert header_len % 256 == 0x80

    policy = BC(OBS_SPACE, ACT_SPACE, hidden_dim=16, n_layers=2, seed=0)
    with safe_open(str(saved_bc), framework="pt") as handle:
        assert set(handle.keys()) == set(policy.state_dict().keys())


def test_metadata_content(saved_bc):
    header = header_of(saved_bc)
    assert header["class"] == "sb3_decil.BC"
    assert header["format_version"] == FORMAT_VERSION
    assert header["package_version"] == __version__
    kwargs = header["kwargs"]
    assert kwargs["hidden_dim"] == 16 and kwargs["n_layers"] == 2 and kwargs["seed"] == 0
    assert kwargs["normalization"] == "standard"
    assert {"learning_rate", "weight_decay", "std_floor"} <= kwargs.keys()
    assert "device" not in kwargs and "observation_space" not in kwargs
    assert space_from_json(header["observation_space"]).shape == (3,)
    assert spaces_equal(space_from_json(header["action_space"]), ACT_SPACE)


def test_env_id_is_saved_when_set_and_checked_on_load(tmp_path, saved_bc):
    assert "env_id" not in header_of(saved_bc) and load_policy(saved_bc).env_id is None
    policy = load_policy(saved_bc)
    policy.env_id = "Pendulum-v1"
    policy.save(tmp_path / "with_env.safetensors")
    assert load_policy(tmp_path / "with_env.safetensors").env_id == "Pendulum-v1"
    # "module:Id" is gymnasium.make's import form: an id from a file must never import code
    for value in (5, "", "X" * 1000, "evilmod:Foo-v0", "os:system"):
        rewrite_header(saved_bc, tmp_path / "bad.safetensors", env_id=value)
        with pytest.raises(CheckpointError, match=r"valid BC \(env id\): .not a registered env id"):
            load_policy(tmp_path / "bad.safetensors")


def test_decil_kwargs_round_trip(tmp_path):
    policy = DeCIL(
        OBS_SPACE,
        ACT_SPACE,
        variant="joint",
        noise_std=0.05,
        action_loss_weight=0.25,
        hidden_dim=16,
        n_layers=2,
        normalization="paper",
        seed=3,
    )
    path = tmp_path / "decil.safetensors"
    policy.save(path)
    header = header_of(path)
    assert header["class"] == "sb3_decil.DeCIL"
    assert header["kwargs"]["variant"] == "joint" and header["kwargs"]["noise_std"] == 0.05
    loaded = load_policy(path, device="cpu")
    assert isinstance(loaded, DeCIL)
    assert (loaded.variant, loaded.noise_std, loaded.action_loss_weight) == ("joint", 0.05, 0.25)
    assert loaded.normalization == "paper" and loaded.obs_normalizer.mode == "paper"
    assert_same_state(loaded, policy)


# ---------------------------------------------------------------------- normalizers travel with the policy
def test_normalizer_buffers_saved_with_policy(tmp_path):
    policy = trained_bc()
    assert bool(policy.obs_normalizer.fitted)
    assert policy.obs_normalizer.scale[2].item() == pytest.approx(policy.std_floor)  # constant dim
    path = tmp_path / "bc.safetensors"
    policy.save(path)

    loaded = load_policy(path, device="cpu")
    for name in ("obs_normalizer", "action_normalizer"):
        ours, theirs = getattr(policy, name), getattr(loaded, name)
        assert torch.equal(ours.mean.cpu(), theirs.mean.cpu())
        assert torch.equal(ours.scale.cpu(), theirs.scale.cpu())
        assert bool(theirs.fitted)
    # The fitted statistics are not the defaults (0, 1), so the check above is meaningful.
    assert not torch.equal(loaded.obs_normalizer.mean.cpu(), torch.zeros(3))
    assert_same_state(loaded, policy)

    observations = small_demos().observations[:5]
    np.testing.assert_array_equal(loaded.predict(observations)[0], policy.predict(observations)[0])


def test_checkpoint_of_format_1_before_qualified_names_loads(tmp_path, saved_bc):
    """Files written before the registry used qualified names store the bare class name."""
    path = tmp_path / "old.safetensors"
    rewrite_header(saved_bc, path, **{"class": "BC"})
    loaded = load_policy(path)
    obs = np.arange(3 * loaded.obs_dim, dtype=np.float32).reshape(3, -1) / 10
    assert type(loaded) is BC
    np.testing.assert_array_equal(loaded.predict(obs)[0], load_policy(saved_bc).predict(obs)[0])


def test_checkpoint_hyperparameters_are_validated_before_building(tmp_path, saved_bc, monkeypatch):
    path = tmp_path / "huge.safetensors"
    rewrite_header(saved_bc, path, kwargs={"hidden_dim": 10**9, "n_layers": 2})
    monkeypatch.setattr(BC, "_build", lambda self: pytest.fail("built before validation"))
    with pytest.raises(CheckpointError, match=r"valid BC \(hyperparameters\).*hidden_dim"):
        load_policy(path)


# ---------------------------------------------------------------------- save errors
def test_save_errors_are_named_and_name_the_target(tmp_path):
    from sb3_decil.errors import SaveError

    policy = BC(OBS_SPACE, ACT_SPACE, hidden_dim=8, n_layers=1, seed=0)
    folder = tmp_path / "a_folder"
    folder.mkdir()
    with pytest.raises(SaveError, match="a_folder: it is a folder"):
        policy.save(folder)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_non_finite_weight_is_not_saved_and_the_previous_file_is_kept(tmp_path, value):
    from sb3_decil.errors import SaveError

    policy = BC(OBS_SPACE, ACT_SPACE, hidden_dim=8, n_layers=1, seed=0)
    path = tmp_path / "policy.safetensors"
    policy.save(path)
    before = path.read_bytes()
    name, weight = next(iter(policy.named_parameters()))
    with torch.no_grad():
        weight.view(-1)[0] = value
    with pytest.raises(SaveError, match=f"'{name}' holds NaN or inf.*nothing was written"):
        policy.save(path)
    assert path.read_bytes() == before
    assert load_policy(path).state_dict()[name].isfinite().all()


def test_nan_is_refused_even_where_inf_is_allowed(tmp_path):
    # MOReL's threshold may be inf (untrained), never NaN
    from sb3_decil import MOReL
    from sb3_decil.errors import SaveError

    policy = MOReL(OBS_SPACE, ACT_SPACE, hidden_dim=8, n_layers=1, seed=0)
    policy.save(tmp_path / "untrained.safetensors")
    policy.threshold.fill_(float("nan"))
    with pytest.raises(SaveError, match="'threshold' holds NaN"):
        policy.save(tmp_path / "nan.safetensors")
    tensors, header = read_checkpoint(
        tmp_path / "untrained.safetensors", may_be_infinite={"threshold"}
    )
    tensors["threshold"] = torch.tensor(float("nan"))
    header["tensor_sha256"] = tensor_checksum(tensors)
    header[CHECKSUM_KEY] = metadata_checksum(header)
    save_file(
        tensors, str(tmp_path / "nan.safetensors"), metadata={METADATA_KEY: json.dumps(header)}
    )
    with pytest.raises(CheckpointError, match="non-finite values.*'threshold'"):
        load_policy(tmp_path / "nan.safetensors")


@pytest.mark.parametrize("call", ["save", "load_policy", "BC.load"])
def test_a_path_that_is_not_a_path_is_a_type_error(call):
    policy = BC(OBS_SPACE, ACT_SPACE, hidden_dim=8, n_layers=1, seed=0)
    run = {"save": policy.save, "load_policy": load_policy, "BC.load": BC.load}[call]
    with pytest.raises(TypeError, match="path must be a str or os.PathLike, got NoneType"):
        run(None)


def test_save_into_a_read_only_folder_is_a_save_error(tmp_path):
    from sb3_decil.errors import SaveError

    policy = BC(OBS_SPACE, ACT_SPACE, hidden_dim=8, n_layers=1, seed=0)
    read_only = tmp_path / "read_only"
    read_only.mkdir()
    read_only.chmod(0o500)
    try:
        if os.access(read_only, os.W_OK):  # root ignores permissions
            pytest.skip("running as a user who can write anywhere")
        with pytest.raises(SaveError, match=r"cannot save to .*read_only/p\.safetensors"):
            policy.save(read_only / "p.safetensors")
    finally:
        read_only.chmod(0o700)


def test_unwritable_location_is_a_save_error():
    from sb3_decil.errors import SaveError

    with pytest.raises(SaveError, match="cannot save to /proc/"):
        BC(OBS_SPACE, ACT_SPACE, hidden_dim=8, n_layers=1).save("/proc/sb3_decil_test.safetensors")


def test_save_writes_through_a_symlink_and_creates_missing_folders(tmp_path):
    policy = BC(OBS_SPACE, ACT_SPACE, hidden_dim=8, n_layers=1, seed=0)
    target = tmp_path / "real.safetensors"
    link = tmp_path / "link.safetensors"
    link.symlink_to(target)
    policy.save(link)
    assert link.is_symlink() and target.is_file()
    assert isinstance(load_policy(link), BC)
    nested = tmp_path / "new" / "folder" / "p.safetensors"
    policy.save(nested)  # documented: missing parent folders are created
    assert nested.is_file()


def test_stale_temp_files_of_dead_savers_are_removed_by_the_next_save(tmp_path):
    policy = BC(OBS_SPACE, ACT_SPACE, hidden_dim=8, n_layers=1, seed=0)
    path = tmp_path / "p.safetensors"
    dead = tmp_path / ".p.safetensors.999999999.0011223344556677.tmp"  # no such pid
    legacy = tmp_path / ".p.safetensors.8899aabbccddeeff.tmp"  # written before pids in names
    alive = tmp_path / f".p.safetensors.{os.getpid()}.aaaaaaaaaaaaaaaa.tmp"
    other = tmp_path / ".q.safetensors.999999999.0011223344556677.tmp"  # another target
    for file in (dead, legacy, alive, other):
        file.write_bytes(b"partial")
    policy.save(path)
    assert not dead.exists() and not legacy.exists()
    assert alive.exists() and other.exists()
