"""The robustness study: quick mode runs, resumes and reports, with the goal check."""

from __future__ import annotations

import subprocess
import sys

import pytest

from benchmarks import robustness
from benchmarks.common import Cell
from benchmarks.report import Entry, Key
from sb3_decil import DeCIL
from sb3_decil.evaluation import evaluate_under_noise


def test_quick_run_writes_cells_and_a_report_and_resumes(tmp_path):
    out = tmp_path / "robustness"
    command = [sys.executable, "-m", "benchmarks.robustness", "run", "--quick", "--out", str(out)]
    first = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    assert len(list((out / "cells").glob("*.json"))) == len(robustness.METHODS)
    # the non-i.i.d. blocks: a cell of their own per method, in a folder of their own
    assert len(list((out / "cells" / "noniid").glob("*.json"))) == len(robustness.METHODS)
    report = (tmp_path / "robustness.md").read_text()
    assert "## intersection" in report and "### sensor" in report and "DeCIL-filter" in report
    for block in robustness.GOAL_BLOCKS:
        assert f"## The goal ({block} block, every study task)" in report
        assert f"### Goal check ({block} block)" in report
    assert "| RecurrentBC |" in report and "| NoisyBC-range |" in report
    assert "## RecurrentBC minus DeCIL-adaptive, seed by seed" in report
    # quick cells train at no clean commit: each noniid cell trained its method again, on the
    # same seed, so its clean return is the iid cell's
    assert f"at {len(robustness.METHODS)} of {len(robustness.METHODS)} (task, method" in report
    assert (tmp_path / "robustness.png").stat().st_size > 10_000
    assert (tmp_path / "robustness.csv").read_text().startswith("task,method,")
    second = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert f"{2 * len(robustness.METHODS)} done, 0 to run" in second.stdout


def test_cells_with_the_same_training_share_its_weights(tmp_path, monkeypatch):
    def cell(method: str) -> Cell:
        return Cell(robustness.INTERSECTION, method, "standard", 0)

    def key(method: str) -> str:
        return robustness.training_key(cell(method), quick=True)

    assert key("BC") == key("BC+EMA0.5") and key("DeCIL") == key("DeCIL-adaptive")
    assert key("DeCIL-filter") == key("DeCIL-adaptive-ctx0.2")
    trainings = ("BC", "BC-stack3", "NoisyBC", "DeCIL", "DeCIL-filter", "DeCIL-filter-range")
    assert len({key(method) for method in trainings}) == len(trainings)

    monkeypatch.setattr(robustness, "clean_commit", lambda: "commit-1")
    fresh = robustness.run_cell(cell("DeCIL-adaptive"), quick=True)
    one_step = robustness.run_cell(cell("DeCIL"), quick=True, trained_dir=tmp_path)

    def no_training(*args, **kwargs):
        raise AssertionError("trained again")

    monkeypatch.setattr(DeCIL, "learn_from_demos", no_training)
    shared = robustness.run_cell(cell("DeCIL-adaptive"), quick=True, trained_dir=tmp_path)
    returns = [
        [(row["level"], row["mean_return"]) for rows in c["evaluations"].values() for row in rows]
        for c in (shared, fresh, one_step)
    ]
    assert returns[0] == returns[1] != returns[2]
    assert shared["train_seconds"] == one_step["train_seconds"]
    assert (shared["trained_by"], fresh["trained_by"]) == ("DeCIL", "DeCIL-adaptive")
    monkeypatch.setattr(robustness, "clean_commit", lambda: "commit-2")  # other code: retrain
    with pytest.raises(AssertionError, match="trained again"):
        robustness.run_cell(cell("DeCIL-adaptive"), quick=True, trained_dir=tmp_path)


def test_a_cell_evaluates_the_clean_level_once_for_all_blocks(monkeypatch):
    evaluated = []

    def recording(policy, make_env, levels, **kwargs):
        evaluated.extend(levels)
        return evaluate_under_noise(policy, make_env, levels, **kwargs)

    monkeypatch.setattr(robustness, "evaluate_under_noise", recording)
    cell = Cell(robustness.INTERSECTION, "BC", "standard", 0)
    evaluations = robustness.run_cell(cell, quick=True)["evaluations"]
    assert evaluated.count(0.0) == 1
    iid = robustness.GROUPS["iid"]
    assert evaluated == [0.0] + [robustness.BLOCKS[block][1] for block in iid]
    assert tuple(evaluations) == iid  # a plain Cell is of group iid
    clean = evaluations["sensor"][0]
    assert clean["level"] == 0.0
    assert all(rows[0] == clean and len(rows) == 2 for rows in evaluations.values())
    assert evaluations["sensor"][1]["mean_return"] != evaluations["actuator"][1]["mean_return"]


def _entry(mean: float, sem: float) -> Entry:
    return Entry(mean, float("nan"), sem, 0.0, 0.0, 1)


def test_goal_check_states_each_criterion():
    table = {}
    for method, values in {
        "BC": (10.0, 5.0),
        "NoisyBC": (10.5, 8.0),
        "DeCIL-filter": (9.85, 9.0),
    }.items():
        for level, value in zip((0.0, 1.0), values, strict=True):
            table[Key("t", method, "standard", None, "sensor", level)] = _entry(value, 0.1)
    methods = ["BC", "NoisyBC", "DeCIL-filter"]
    lines = robustness.goal_check(table, "t", methods)
    # clean: only the 2% of BC counts (NoisyBC's better clean return does not)
    assert "clean within 2% of BC: yes" in lines[0] and "best other" not in lines[0]
    assert "within 1 SEM: yes" in lines[1] and "DeCIL beats BC by > 2 SEM: yes" in lines[1]
    assert lines[-1] == "- **DeCIL-filter: goal met at 2 of 2 sensor levels**"
    table[Key("t", "NoisyBC", "standard", None, "sensor", 1.0)] = _entry(9.5, 0.1)
    table[Key("t", "DeCIL-filter", "standard", None, "sensor", 1.0)] = _entry(9.3, 0.1)
    table[Key("t", "DeCIL-filter", "standard", None, "sensor", 0.0)] = _entry(9.7, 0.1)
    lines = robustness.goal_check(table, "t", methods)
    assert "clean within 2% of BC: **no**" in lines[0] and "within 1 SEM: **no**" in lines[1]
    assert lines[-1] == "- **DeCIL-filter: goal met at 0 of 2 sensor levels**"


def test_goal_overview_names_every_task_and_level_that_fails():
    table = {}
    for task, decil in (("a", 9.0), ("b", 7.0)):
        for method, value in (("BC", 5.0), ("NoisyBC", 8.0), ("DeCIL-filter", decil)):
            table[Key(task, method, "standard", None, "sensor", 1.0)] = _entry(value, 0.1)
            table[Key(task, method, "standard", None, "sensor", 0.0)] = _entry(10.0, 0.1)
    assert robustness.goal_overview(table, ["a", "b"]) == [
        "**The goal is not met by any fixed configuration** with cells at every (task, level) "
        "pair; DeCIL-filter meets it at the most pairs (3 of 4).",
        "",
        "- **DeCIL-filter**: met at 3 of 4 (task, level) pairs; not met at b k=1",
    ]
    table[Key("b", "DeCIL-filter", "standard", None, "sensor", 1.0)] = _entry(8.5, 0.1)
    assert robustness.goal_overview(table, ["a", "b"])[0] == (
        "**The goal is met by DeCIL-filter** on every (task, level) pair stored."
    )
    # a configuration with cells on task a only meets the goal there, and is not the verdict
    for level in (0.0, 1.0):
        table[Key("a", "DeCIL-adaptive", "standard", None, "sensor", level)] = _entry(10.0, 0.1)
    table[Key("b", "DeCIL-filter", "standard", None, "sensor", 1.0)] = _entry(7.0, 0.1)
    overview = robustness.goal_overview(table, ["a", "b"])
    assert overview[0].startswith("**The goal is not met by any fixed configuration** with")
    assert overview[-1] == (
        "- **DeCIL-adaptive**: met at 2 of 2 (task, level) pairs (it has cells at 2 of the 4 "
        "pairs only)"
    )
    # a configuration with cells in another block only is named once, not counted
    table[Key("a", "DeCIL-unrolled", "standard", None, "sensor-ou", 1.0)] = _entry(10.0, 0.1)
    overview = robustness.goal_overview(table, ["a", "b"])
    assert overview[-1] == "- without cells in this block: DeCIL-unrolled"
    assert not any("met at 0 of 0" in line for line in overview)


def test_top_counts_count_each_row_within_its_own_sem_of_the_best_on_its_pairs():
    table = {}
    levels = robustness.BLOCKS["sensor"]
    for level in levels:
        for method, value, sem in (
            ("BC", 5.0, 0.1),
            ("RecurrentBC", 9.0, 0.1),
            ("DeCIL-adaptive", 8.95, 0.1),  # within its SEM of the best
            ("NoisyBC", 8.8, 0.1),  # 0.2 below: not at the top
            ("Expert", 100.0, 0.1),  # the expert is no row to beat
        ):
            table[Key("t", method, "standard", None, "sensor", level)] = _entry(value, sem)
    table[Key("u", "BC", "standard", None, "sensor", 0.0)] = _entry(5.0, 0.1)
    table[Key("u", "NoisyBC", "standard", None, "sensor", 0.0)] = _entry(6.0, 0.1)
    n = len(levels)
    assert robustness.top_counts(table, ["t", "u"]) == {
        "RecurrentBC": (n, n),
        "DeCIL-adaptive": (n, n),
        "NoisyBC": (1, n + 1),
        "BC": (0, n + 1),
    }
    assert robustness.top_overview(table, ["t", "u"])[0] == (
        f"- RecurrentBC: at the top at {n} of its {n} pairs (it has cells at {n} of the {2 * n})"
    )


def test_paired_differences_pair_each_seed_with_its_own_baseline():
    def cell(method, seed, value, sem=0.5):
        rows = [{"level": 0.0, "mean_return": 10.0, "sem_return": sem}]
        rows.append({"level": 1.0, "mean_return": value, "sem_return": sem})
        return {
            "cell": {"task": "t", "method": method, "seed": seed},
            "evaluations": {"sensor": rows},
        }

    cells = [cell("A", 0, 7.0), cell("B", 0, 5.0), cell("A", 1, 9.0), cell("B", 1, 3.0)]
    cells.append(cell("A", 2, 100.0))  # no baseline on seed 2: left out
    differences = robustness.paired_differences(cells, "t", "A", "B")
    assert differences[0.0] == (0.0, 0.0, 2)
    mean, sem, n = differences[1.0]  # per-seed gaps 2 and 6
    assert (mean, n) == (4.0, 2) and sem == pytest.approx(2.0)  # std 2.83 / sqrt(2)
    one_seed = robustness.paired_differences(cells[:2], "t", "A", "B")
    assert one_seed[1.0] == (2.0, 0.5, 1)  # one seed: A's episode SEM
    assert robustness.paired_differences(cells, "other", "A", "B") == {}


def test_seeds_label_says_when_methods_have_different_seeds():
    def cells(*method_seeds):
        return [{"cell": {"task": "t", "method": m, "seed": s}} for m, s in method_seeds]

    assert robustness.seeds_label(cells(("BC", 0), ("DeCIL", 0)), "t") == "1 seed"
    both = cells(("BC", 0), ("BC", 1), ("DeCIL", 0), ("DeCIL", 1))
    assert robustness.seeds_label(both, "t") == "2 seeds"
    assert robustness.seeds_label(both[:3], "t") == "1-2 seeds per method"


def test_level_summary_has_a_column_per_task_and_marks_missing_cells():
    table = {
        Key("intersection", "BC", "standard", None, "sensor", 1.0): _entry(9.0, 0.5),
        Key("door-open-v3", "BC", "standard", None, "sensor", 1.0): Entry(
            1000.0, float("nan"), 20.0, 0.25, 0.75, 1
        ),
        Key("door-open-v3", "DeCIL", "standard", None, "sensor", 2.0): _entry(5.0, 0.1),
    }
    seeds = {"intersection": "3 seeds", "door-open-v3": "1 seed"}
    lines = robustness.level_summary(table, ["intersection", "door-open-v3"], seeds, 1.0)
    assert lines[0] == "| method | intersection (3 seeds) | door-open-v3 (1 seed) |"
    # Intersection reports no success; MetaWorld adds the final-step / any-step success rates
    assert lines[2] == "| BC | 9.00 ± 0.50 | 1000.00 ± 20.00 (0.25 / 0.75) |"
    assert lines[3] == "| DeCIL | – | – |"


def test_the_select_row_copies_the_cell_of_the_row_chosen_per_seed(tmp_path):
    def cell(method, seed, value):
        rows = [{"level": 0.0, "mean_return": value, "sem_return": 0.5, "success_any": float("nan"),
                 "success_final": float("nan"), "n_episodes": 3, "episodes_per_s": 1.0}]  # fmt: skip
        return {"cell": {"task": "intersection", "method": method, "normalization": "standard",
                         "seed": seed, "sigma": None}, "evaluations": {"sensor": rows}}  # fmt: skip

    a, ctx = robustness.SELECTION_CHOICES
    cells = [cell(a, 0, 1.0), cell(ctx, 0, 2.0), cell(a, 1, 3.0), cell(ctx, 1, 4.0)]
    cells += [cell("BC", 0, 2.5), cell("BC", 1, 2.5)]
    chosen = {("intersection", 0): ctx, ("intersection", 1): a, ("intersection", 2): a}
    selected = robustness.selected_cells(cells, chosen)
    assert [(c["cell"]["method"], c["cell"]["seed"], c["selected_from"]) for c in selected] == [
        (robustness.SELECTED, 0, ctx),
        (robustness.SELECTED, 1, a),
    ]  # seed 2's chosen cell is not stored: left out
    assert [c["evaluations"]["sensor"][0]["mean_return"] for c in selected] == [2.0, 3.0]
    assert cells[1]["cell"]["method"] == ctx  # the stored cells are not renamed

    import json

    for directory, stored in (("robustness/cells", cells), ("context_noise_selection/cells", [])):
        (tmp_path / directory).mkdir(parents=True)
        for i, c in enumerate(stored):
            (tmp_path / directory / f"{i}.json").write_text(json.dumps(c))
    for (task, seed), method in chosen.items():
        selection = {"cell": {"task": task, "seed": seed}, "chosen": method, "errors": {}}
        (tmp_path / f"context_noise_selection/cells/{seed}.json").write_text(json.dumps(selection))
    report = robustness.write_report(tmp_path / "robustness").read_text()
    assert f"| {robustness.SELECTED} | 2.50 ± 0.50 |" in report  # seeds 0 and 1: (2 + 3) / 2
    # clean within 2% of BC's 2.5: the ctx0.2 row (3.0) and the select row (2.5), not the
    # default training's (2.0); the select row is no fixed setting, so not in the verdict
    assert "**The goal is met by DeCIL-adaptive-ctx0.2** on every" in report
    assert "not in the verdict): met at 1 of 1" in report
    selection["chosen"] = "BC"
    (tmp_path / "context_noise_selection/cells/2.json").write_text(json.dumps(selection))
    with pytest.raises(ValueError, match="outside"):
        robustness.write_report(tmp_path / "robustness")


def test_a_noniid_cell_evaluates_its_blocks_on_the_iid_cells_weights(tmp_path, monkeypatch):
    def cell(group: str) -> robustness.StudyCell:
        return robustness.StudyCell(
            robustness.INTERSECTION, "RecurrentBC", "standard", 0, group=group
        )

    assert cell("iid").name == "intersection__RecurrentBC__standard__s0"
    assert cell("noniid").name == "noniid/intersection__RecurrentBC__standard__s0"
    monkeypatch.setattr(robustness, "clean_commit", lambda: "commit-1")
    iid = robustness.run_cell(cell("iid"), quick=True, trained_dir=tmp_path)

    def no_training(*args, **kwargs):
        raise AssertionError("trained again")

    monkeypatch.setattr(robustness.RecurrentBC, "learn_from_demos", no_training)
    noniid = robustness.run_cell(cell("noniid"), quick=True, trained_dir=tmp_path)
    assert tuple(noniid["evaluations"]) == robustness.GROUPS["noniid"]
    assert noniid["cell"]["group"] == "noniid" and noniid["trained_by"] == "RecurrentBC"
    ou, outliers = noniid["evaluations"].values()
    assert ou[0] is outliers[0]  # one clean evaluation, on the iid cell's weights
    clean = iid["evaluations"]["sensor"][0]
    assert (ou[0]["level"], ou[0]["mean_return"]) == (0.0, clean["mean_return"])
    assert ou[1]["level"] == outliers[1]["level"] == 1.0
    assert ou[1]["mean_return"] != outliers[1]["mean_return"]


def test_the_plan_runs_each_methods_groups_in_a_row_and_new_tasks_after_old_ones():
    cells = robustness.plan(("intersection", "faucet-open-v3"), ("BC", "RecurrentBC"), 1)
    assert [(c.task, c.method, c.group) for c in cells] == [
        ("intersection", "BC", "iid"),
        ("intersection", "BC", "noniid"),
        ("intersection", "RecurrentBC", "iid"),
        ("intersection", "RecurrentBC", "noniid"),
        ("faucet-open-v3", "BC", "iid"),
        ("faucet-open-v3", "BC", "noniid"),
        ("faucet-open-v3", "RecurrentBC", "iid"),
        ("faucet-open-v3", "RecurrentBC", "noniid"),
    ]
    assert [c.group for c in robustness.plan(("push-v3",), ("BC",), 2, ("noniid",))] == [
        "noniid",
        "noniid",
    ]
    assert set(robustness.FRESH_TASKS) <= set(robustness.TASKS)
    assert "window-close-v3" not in robustness.TASKS  # reserved for the outside check


def test_the_stored_cells_are_the_plans_iid_cells_of_the_earlier_rows_and_tasks():
    # a run of the full plan counts every committed cell as done: none is run again
    stored = {path.stem for path in (robustness.DEFAULT_OUT / "cells").glob("*.json")}
    earlier = [m for m in robustness.METHODS if m not in robustness.CHALLENGERS]
    tasks = [t for t in robustness.TASKS if t not in robustness.FRESH_TASKS]
    planned = robustness.plan(tuple(tasks), tuple(earlier), 3, ("iid",))
    assert {cell.name for cell in planned} <= stored
    assert len(planned) == 216
    names = {
        robustness.training_key(Cell("push-v3", method, "standard", 0), quick=False)
        for method in ("BC", "NoisyBC", "NoisyBC-1.0", "NoisyBC-range", "RecurrentBC")
    }
    assert len(names) == 5  # the new rows train weights of their own


def test_the_goal_is_judged_per_block_and_the_challengers_are_paired():
    def cell(method, block, value):
        rows = [
            {"level": level, "mean_return": 10.0 if level == 0 else value, "sem_return": 0.1,
             "success_any": float("nan"), "success_final": float("nan"), "n_episodes": 3,
             "episodes_per_s": 1.0}
            for level in robustness.BLOCKS[block]
        ]  # fmt: skip
        return {"cell": {"task": "intersection", "method": method, "normalization": "standard",
                         "seed": 0, "sigma": None}, "evaluations": {block: rows}}  # fmt: skip

    cells = [cell("BC", "sensor-ou", 5.0), cell("RecurrentBC", "sensor-ou", 9.0)]
    cells.append(cell("DeCIL-adaptive", "sensor-ou", 8.0))
    table = robustness.aggregate(cells)
    overview = robustness.goal_overview(table, ["intersection"], "sensor-ou")
    assert overview[-1].startswith("- **DeCIL-adaptive**: met at 1 of 3 (task, level) pairs")
    assert robustness.goal_overview(table, ["intersection"], "sensor") == [
        "No (task, level) pair has BC's cells to check the goal against yet."
    ]
    paired = robustness.paired_table(cells, ["intersection"], ("RecurrentBC", "DeCIL-adaptive"),
                                     "sensor-ou")  # fmt: skip
    assert (
        paired[2] == "| intersection (1) | +0.00 ± 0.10 (+0.0) | +1.00 ± 0.10 (+10.0) | "
        "+1.00 ± 0.10 (+10.0) |"
    )


def test_decil_robust_is_the_configuration_that_meets_the_goal_at_the_most_stored_pairs():
    # DeCIL.robust must follow the committed cells: when new cells change the study's best
    # fixed configuration on the sensor block, this fails until ROBUST_SETTINGS follows
    from benchmarks.common import load_cells
    from benchmarks.report import aggregate
    from sb3_decil.policies.decil import ROBUST_SETTINGS

    table = aggregate(load_cells(robustness.DEFAULT_OUT / "cells"))
    tasks = [t for t in robustness.TASKS if t not in robustness.FRESH_TASKS]
    counts = robustness.goal_counts(table, tasks, "sensor")
    best = robustness.best_fixed_configuration(counts)
    assert best is not None and counts[best][1] == 36
    variant = robustness.VARIANTS[best]
    assert variant.policy is DeCIL and not variant.task_kwargs and variant.epoch_factor == 1
    assert dict(variant.kwargs) == ROBUST_SETTINGS


def test_best_fixed_configuration_skips_partial_and_selected_rows():
    counts = {
        "DeCIL": (3, 10, []),
        "DeCIL-adaptive": (6, 10, []),
        "DeCIL-unrolled": (5, 5, []),  # cells at half the pairs: not judged
        robustness.SELECTED: (9, 10, []),  # chooses per task: no fixed configuration
    }
    assert robustness.best_fixed_configuration(counts) == "DeCIL-adaptive"
    assert robustness.best_fixed_configuration({"DeCIL": (0, 0, [])}) is None
