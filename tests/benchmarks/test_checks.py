"""Quick modes of the one-off check scripts: each runs as ``python -m`` from the repo root."""

from __future__ import annotations

import pytest

from tests.helpers import run_module


def _run(*args: str, timeout: int = 300) -> str:
    return run_module(*args, timeout=timeout).stdout


def test_intersection_speed_quick(tmp_path):
    out = tmp_path / "speed.md"
    printed = _run("benchmarks.intersection_speed", "--quick", "--out", str(out))
    text = out.read_text()
    assert text in printed
    assert "Collecting 4 episodes x 20 steps x 2 cars = 160 Boltzmann decisions" in text
    assert "| reference per-candidate loop |" in text and "| vectorized, all episodes" in text


def test_normalization_check_quick(tmp_path):
    pytest.importorskip("metaworld")
    printed = _run("benchmarks.normalization_check", "--quick", "--data-dir", str(tmp_path))
    assert "dims are constant in the demos" in printed
    assert "| 5 |" in printed  # the weight-decay table's last budget
    assert "| BC | 1e-06 |" in printed  # the jitter table
    assert "| NoisyBC |" in printed  # the sensitivity table


def test_diffusion_check_quick(tmp_path):
    pytest.importorskip("metaworld")
    printed = _run("benchmarks.diffusion_check", "--quick", "--data-dir", str(tmp_path))
    assert "| epochs | train s | val loss | 2 DDIM steps | 5 DDIM steps |" in printed
    assert "\n| 5 |" in printed
