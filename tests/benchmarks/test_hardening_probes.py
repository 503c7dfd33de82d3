"""The hardening study's probe classes: the harness tells each outcome apart, and every class
(quick size) ends refused or correct, with no hang, silent result, wrong exception type or
code execution."""

from __future__ import annotations

import mmap
import time

import numpy as np
import pytest

from benchmarks import hardening
from benchmarks.hardening import Probe, run_probe


def test_the_harness_tells_every_outcome_apart():
    probes = {
        "refused": Probe("r", lambda: (_ for _ in ()).throw(ValueError("no")), (ValueError,)),
        "correct": Probe("c", lambda: np.ones(3), (ValueError,), may_succeed=True),
        "accepted": Probe("a", lambda: np.ones(3), (ValueError,)),
        "silent": Probe("s", lambda: np.array([np.nan]), (ValueError,), may_succeed=True),
        "KeyError": Probe("k", lambda: {}["x"], (ValueError,)),
        "hang": Probe("h", lambda: time.sleep(5), (ValueError,), timeout=1),
    }
    outcomes = {name: run_probe(probe)["outcome"] for name, probe in probes.items()}
    assert {name: outcome.split(":")[0] for name, outcome in outcomes.items()} == {
        name: name for name in probes
    }
    assert outcomes["hang"] == "hang" and run_probe(probes["hang"])["seconds"] < 2
    counts = hardening.summarize({n: run_probe(p) for n, p in probes.items() if n != "hang"})
    assert (counts["refused"], counts["correct"], counts["silent"], counts["wrong"]) == (1, 1, 2, 1)


def test_the_harness_measures_a_probes_peak_memory():
    def allocate() -> None:
        # 64 MB of fresh anonymous pages, written and freed before the probe returns (an
        # allocator could hand numpy memory that is already resident)
        block = mmap.mmap(-1, 64 * 2**20)
        block.write(b"\x01" * len(block))
        block.close()

    assert run_probe(Probe("m", allocate, (), may_succeed=True))["mb"] > 50
    assert run_probe(Probe("n", lambda: None, (), may_succeed=True))["mb"] < 10


@pytest.mark.slow
@pytest.mark.parametrize("name", list(hardening.PROBE_CLASSES))
def test_every_probe_of_a_class_is_refused_or_correct(name, tmp_path):
    marker = tmp_path / "code_ran"
    results = hardening.run_class(name, tmp_path / "work", quick=True, marker=marker)
    bad = {probe: r for probe, r in results.items() if r["outcome"] not in hardening.GOOD_OUTCOMES}
    assert not bad, bad
    assert not marker.exists(), "a probe ran code from a file"
    counts = hardening.summarize(results)
    assert counts["tried"] >= 2 and counts["max_s"] < 30, counts
