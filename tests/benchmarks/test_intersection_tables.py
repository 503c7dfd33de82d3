"""The Intersection tables study: demos per run, DART's label budget, the report's entries
(its quick run is part of ``tests/benchmarks/test_reproduce.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import intersection_tables as tables


@pytest.mark.parametrize("n_demos", tables.DEMO_COUNTS)
def test_dart_gets_exactly_the_labels_of_the_other_methods(n_demos):
    initial, rounds, per_round = tables.dart_schedule(n_demos)
    assert initial >= 1 and rounds >= 1 and per_round >= 1
    assert initial + rounds * per_round == n_demos


def test_runs_have_fresh_demos_nested_across_demo_counts():
    two, five = tables.run_demos(0, 2), tables.run_demos(0, 5)
    assert two.n_episodes == 2 and five.n_episodes == 5
    np.testing.assert_array_equal(two.observations, five.select_episodes(range(2)).observations)
    other_run = tables.run_demos(1, 2)
    assert not np.array_equal(two.observations, other_run.observations)


def test_entries_are_mean_std_over_runs_and_sem():
    means = np.array([10.0, 12.0, 14.0])
    assert tables._fmt_runs(means) == "12.00 ± 2.00 [1.15]"


def test_reference_expert_follows_the_case():
    shifted = tables.reference_expert_returns("case 3", 20, seed=0)
    default = tables.reference_expert_returns("case 1", 20, seed=0)
    assert shifted.shape == default.shape == (20,)
    assert not np.allclose(shifted, default)


def test_bad_arguments_are_rejected():
    with pytest.raises(SystemExit):
        tables.main(["run", "--demos", "7"])
    with pytest.raises(SystemExit):
        tables.main(["run", "--workers", "0"])
