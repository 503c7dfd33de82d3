"""benchmarks.discrete's quick mode: every row of both tasks (imitation's only where installed)."""

from __future__ import annotations

import importlib.util

from tests.helpers import run_module


def test_discrete_quick(tmp_path):
    out = tmp_path / "discrete.md"
    printed = run_module("benchmarks.discrete", "--quick", "--out", str(out)).stdout
    text = out.read_text()
    assert text in printed
    for heading in ("## CartPole-v1 (Discrete(2))", "## sb3_decil/Intersection-v0"):
        assert heading in text
    assert text.count("| BC (ours) |") == text.count("| DeCIL (ours) |") == 2
    has_imitation = importlib.util.find_spec("imitation") is not None
    assert (text.count("| imitation bc.BC |") == 2) == has_imitation
