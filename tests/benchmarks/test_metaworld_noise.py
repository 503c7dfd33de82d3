"""The MetaWorld noise study: its plan, variants and report (the full run is not a test)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from gymnasium import spaces

from benchmarks import metaworld_noise as mw
from benchmarks.common import RESULTS, Cell
from benchmarks.metaworld_setup import HAND_DIMS, VARIANTS, make_policy
from benchmarks.report import Entry, Key
from tests.helpers import run_module


@pytest.mark.slow
def test_metaworld_noise_quick_mode_runs_and_resumes(quick_reproduction):
    pytest.importorskip("metaworld")
    out = quick_reproduction.out / "metaworld_noise"
    cells = sorted((out / "cells").glob("*.json"))
    assert [c.name for c in cells] == [  # the smoke run's normalization (benchmarks.reproduce)
        "drawer-close-v3__BC__standard__s0.json",
        "drawer-close-v3__DeCIL__standard__s0.json",
    ]
    cell = json.loads(cells[0].read_text())
    rows = cell["evaluations"]["mix"]
    assert [row["level"] for row in rows] == [0.0, 1e-4]
    assert all(row["n_episodes"] == 3 for row in rows)
    assert "benchmarks.metaworld_noise run" in cell["provenance"]["command"]
    assert "--quick" in cell["provenance"]["command"]
    report = (out / "metaworld_noise.md").read_text()
    assert "drawer-close-v3" in report and "(paper, v2)" in report
    assert (out / "metaworld_noise_drawer-close-v3.png").stat().st_size > 0
    command = ["benchmarks.metaworld_noise", "run", "--quick", "--out", str(out)]
    second = run_module(*command, "--normalizations", "standard")
    assert "2 done, 0 to run" in second.stdout


def test_plan_puts_the_first_seed_first_and_filters_normalizations():
    tasks = ("drawer-close-v3", "coffee-pull-v3")
    cells = mw.plan(tasks, (0, 1), sigma_sweep=True, methods=("BC", "StableBC"))
    assert len(cells) == 2 * 2 * 3 * 2 + 2 * len(mw.SIGMA_SWEEP)
    seeds = [cell.seed for cell in cells]
    assert seeds == sorted(seeds)  # seed 0 and its sweep before any seed-1 cell
    assert len({cell.name for cell in cells}) == len(cells)
    only = mw.plan(tasks, (0,), sigma_sweep=False, methods=("BC",), normalizations=("standard",))
    assert [(c.task, c.normalization) for c in only] == [(t, "standard") for t in tasks]


def test_variants_build_the_configured_policies():
    observation_space = spaces.Box(-np.inf, np.inf, shape=(39,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

    def build(method, normalization="standard", sigma=None):
        cell = Cell("button-press-topdown-v3", method, normalization, seed=2, sigma=sigma)
        return make_policy(cell, observation_space, action_space)

    decil = build("DeCIL", "paper-jittered")
    assert (decil.noise_std, decil.action_loss_weight, decil.residual) == (0.005, 0.1, "none")
    assert (decil.normalization, decil.learning_rate, decil.weight_decay) == ("paper", 4e-4, 1e-5)
    sigma = build("DeCIL-sigma", sigma=0.05)
    assert (sigma.noise_std, sigma.residual) == (0.05, "next_state")
    assert tuple(build("StableBC").controlled_dims) == HAND_DIMS
    assert build("StableBC-full").controlled_dims is None
    assert type(build("DiffusionPolicy-3x")) is type(build("DiffusionPolicy"))
    assert VARIANTS["DiffusionPolicy-3x"].epoch_factor == 3
    assert set(mw.METHODS) < set(VARIANTS)


def test_summary_ranks_sigmas_and_finds_the_break_level():
    def entry(mean):
        return Entry(mean_return=mean, std_seeds=float("nan"), sem_episodes=1.0,
                     success_final=1.0, success_any=1.0, n_seeds=1)  # fmt: skip

    table = {}
    for task, scale in (("drawer-close-v3", 4000.0), ("coffee-pull-v3", 2000.0)):
        for sigma in mw.SIGMA_SWEEP:
            kept = 1.0 - abs(np.log10(sigma / 0.1)) / 3  # best at 0.1 on both tasks
            for level in mw.SIGMA_LEVELS:
                value = scale if level == 0.0 else scale * kept
                table[Key(task, "DeCIL-sigma", "standard", sigma, "mix", level)] = entry(value)
        for level in mw.EXTENDED_LEVELS:  # BC halves its clean return from 3e-2 on
            value = scale if level < 3e-2 else scale / 3
            table[Key(task, "BC", "standard", None, "mix", level)] = entry(value)
    scores = mw.sigma_sweep_scores(table, ["drawer-close-v3", "coffee-pull-v3"])
    assert max(scores, key=lambda s: scores[s][0]) == 0.1
    se = np.sqrt(3 / 4000**2 + 3 / 2000**2) / 6  # episode SEM 1.0 on 3 noisy levels per task
    np.testing.assert_allclose(scores[0.1], (1.0, se, 1.0))
    del table[Key("coffee-pull-v3", "DeCIL-sigma", "standard", 0.5, "mix", 1e-2)]
    assert 0.5 not in mw.sigma_sweep_scores(table, ["drawer-close-v3", "coffee-pull-v3"])
    text = "\n".join(mw.summary_lines(table, ["drawer-close-v3", "coffee-pull-v3"]))
    assert "| drawer-close-v3 | BC | 4000 | 0.03 |" in text


def test_committed_report_is_what_the_committed_cells_give(tmp_path):
    shutil.copytree(mw.DEFAULT_OUT / "cells", tmp_path / "cells")
    shutil.copy(RESULTS / mw.NOTES, tmp_path / mw.NOTES)
    mw.write_report(tmp_path)
    for name in ("metaworld_noise.md", "metaworld_noise.csv"):
        assert (tmp_path / name).read_text() == (RESULTS / name).read_text(), name
