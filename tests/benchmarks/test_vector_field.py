"""The Fig. 1 script: quick mode writes the figure and a report with both trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import vector_field


@pytest.mark.slow
def test_quick_run_writes_the_figure_and_the_distances(quick_reproduction):
    tmp_path = quick_reproduction.out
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
