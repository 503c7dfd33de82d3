"""Tests of sb3_decil.files: atomic writes keep the previous file on any failure."""

from __future__ import annotations

import os
import sys

import gymnasium as gym
import numpy as np
import pytest

from sb3_decil.files import atomic_write


def test_atomic_write_writes_and_replaces(tmp_path):
    path = tmp_path / "sub" / "file.bin"  # the folder is created
    atomic_write(path, lambda handle: handle.write(b"first"))
    assert path.read_bytes() == b"first"
    atomic_write(path, lambda handle: handle.write(b"second"))
    assert path.read_bytes() == b"second"
    assert os.listdir(path.parent) == ["file.bin"]


@pytest.mark.parametrize("exception", [RuntimeError, KeyboardInterrupt])
def test_atomic_write_failure_keeps_previous_content(tmp_path, exception):
    path = tmp_path / "file.bin"
    path.write_bytes(b"previous content")

    def write(handle):
        handle.write(b"half of the new cont")
        raise exception("crash while writing")

    with pytest.raises(exception, match="crash while writing"):
        atomic_write(path, write)
    assert path.read_bytes() == b"previous content"
    assert os.listdir(tmp_path) == ["file.bin"]  # no temp file left behind


def test_atomic_write_failure_without_previous_file_leaves_nothing(tmp_path):
    def write(handle):
        handle.write(b"partial")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(tmp_path / "file.bin", write)
    assert os.listdir(tmp_path) == []


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX permissions")
def test_atomic_write_file_mode_follows_umask(tmp_path):
    old_umask = os.umask(0o022)
    try:
        atomic_write(tmp_path / "file.bin", lambda handle: handle.write(b"x"))
        with open(tmp_path / "plain.bin", "wb") as handle:
            handle.write(b"x")
    finally:
        os.umask(old_umask)
    mode = (tmp_path / "file.bin").stat().st_mode & 0o777
    assert mode == (tmp_path / "plain.bin").stat().st_mode & 0o777 == 0o644


def test_a_leading_tilde_is_the_home_folder_for_every_path_argument(
    tmp_path, monkeypatch, intersection_env, intersection_demos
):
    """Checkpoints, demos, exports and demo caches saved to and loaded from ``~/...`` live in
    the home folder, not in a folder named ``~`` below the working directory."""
    from sb3_decil import BC, Demos, load_policy
    from sb3_decil.data import collect_demos
    from sb3_decil.envs import IntersectionExpert
    from tests.helpers import TINY

    home, work = tmp_path / "home", tmp_path / "work"
    home.mkdir()
    work.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(work)
    policy = BC(intersection_env.observation_space, intersection_env.action_space, **TINY)
    policy.learn_from_demos(intersection_demos, n_epochs=1)
    policy.save("~/bc.safetensors")
    intersection_demos.save("~/demos.npz")
    made = []

    def make_env(seed):
        made.append(seed)
        return gym.make("sb3_decil/Intersection-v0")

    collect_demos(make_env, IntersectionExpert(), 1, seed=0, cache_path="~/cache/d.npz")
    again = collect_demos(make_env, IntersectionExpert(), 1, seed=0, cache_path="~/cache/d.npz")
    assert sorted(p.name for p in home.rglob("*") if p.is_file()) == [
        "bc.safetensors",
        "d.npz",
        "demos.npz",
    ]
    assert list(work.iterdir()) == []
    assert len(made) == 1  # the second call read the cache in the home folder
    assert len(again) == len(Demos.load(home / "cache" / "d.npz"))
    observations = intersection_demos.observations[:5]
    np.testing.assert_array_equal(
        load_policy("~/bc.safetensors").predict(observations)[0], policy.predict(observations)[0]
    )
    assert len(Demos.load("~/demos.npz")) == len(intersection_demos)
