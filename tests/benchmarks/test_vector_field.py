"""The Fig. 1 script: quick mode writes the figure and a report with both trajectories."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from benchmarks import vector_field


def test_quick_run_writes_the_figure_and_the_distances(tmp_path):
    command = [sys.executable, "-m", "benchmarks.vector_field", "--quick", "--out", str(tmp_path)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "vector_field.png").stat().st_size > 10_000
    report = (tmp_path / "vector_field.md").read_text()
    assert "| f only |" in report and "| f + d |" in report and "100 epochs" in report


def test_offsets_are_zero_on_the_manifold_and_skip_points_outside_the_figure():
    x = np.linspace(-5, 5, 11)
    on_sine = np.stack([x, np.sin(x)], axis=1)
    assert len(vector_field.manifold_offsets(on_sine)) == np.sum(np.abs(x) <= 1.2 * np.pi)
    np.testing.assert_allclose(vector_field.manifold_offsets(on_sine), 0.0, atol=1e-12)
    below = on_sine - [0.0, 0.5]
    np.testing.assert_allclose(vector_field.manifold_offsets(below), -0.5)
