"""The README's examples run exactly as written (and its length stays a user's page)."""

from __future__ import annotations

import re
import shlex
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from sb3_decil import HyperparameterError, load_policy
from sb3_decil.cli import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"
SENSOR_NOISE_PAGE = README.parent / "docs" / "guide" / "sensor-noise.md"
POLICIES_PAGE = README.parent / "docs" / "guide" / "policies.md"


def _quickstart() -> str:
    text = README.read_text()
    section = text.split("## Quickstart", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, flags=re.S)
    assert match, "README has no python block under '## Quickstart'"
    return match.group(1)


def test_the_readme_is_a_users_page():
    assert len(README.read_text().splitlines()) <= 200


def test_quickstart_is_short():
    assert len(_quickstart().strip().splitlines()) <= 20


@pytest.mark.slow
def test_quickstart_runs_as_written(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    exec(compile(_quickstart(), "README quickstart", "exec"), {"__name__": "__readme__"})
    assert (tmp_path / "decil.safetensors").is_file()
    printed = capsys.readouterr().out
    mean = float(re.search(r"DeCIL return (-?[\d.]+)", printed).group(1))
    assert mean > 10.0, printed  # the expert scores ~15, a policy that does not move ~ -0.5


@pytest.mark.slow
def test_sensor_noise_example_runs_and_the_adaptive_filter_helps(capsys):
    """Clean, the adaptive filter acts as the one-step policy; at 2x noise it beats it."""
    text = README.read_text().split("## Under sensor noise", 1)[1]
    code = re.search(r"```python\n(.*?)```", text, flags=re.S).group(1)
    exec(compile(code, "README sensor noise", "exec"), {"__name__": "__readme__"})
    returns = {
        line.split()[0]: [float(x) for x in re.findall(r"k=[\d.]+: (-?[\d.]+)", line)]
        for line in capsys.readouterr().out.splitlines()
    }
    one_step, adaptive = returns["one_step"], returns["adaptive_filter"]
    assert len(one_step) == len(adaptive) == 3, returns
    assert abs(adaptive[0] - one_step[0]) < 0.1 and one_step[0] > 10.0, returns
    assert adaptive[2] > one_step[2] + 0.5, returns


@pytest.mark.slow
def test_discrete_actions_example_clones_cartpole(capsys):
    """The docs' Discrete example (the README points there): DeCIL balances CartPole."""
    text = POLICIES_PAGE.read_text().split("### Discrete actions", 1)[1]
    code = re.search(r"```python\n(.*?)```", text, flags=re.S).group(1)
    exec(compile(code, "docs discrete actions", "exec"), {"__name__": "__readme__"})
    printed = capsys.readouterr().out
    assert float(re.search(r"DeCIL on CartPole: (\d+) of 500", printed).group(1)) >= 450


def test_selection_example_runs_and_scores_both_candidates(capsys):
    """The docs' selection example: both candidates trained and scored, the lower chosen."""
    text = SENSOR_NOISE_PAGE.read_text().split("## Which training to filter with", 1)[1]
    code = re.findall(r"```python\n(.*?)```", text, flags=re.S)[0]
    namespace = {"__name__": "__readme__"}
    exec(compile(code, "README selection", "exec"), namespace)
    selection = namespace["selection"]
    assert set(selection.errors) == {"context_noise_std=0.0", "context_noise_std=0.2"}
    assert selection.best == min(selection.errors, key=selection.errors.get)
    assert selection.errors["context_noise_std=0.0"] != selection.errors["context_noise_std=0.2"]
    assert capsys.readouterr().out.startswith(selection.best)
    chosen = float(selection.best.split("=")[1])
    assert namespace["policy"].hyperparameters.context_noise_std == chosen
    assert namespace["policy"].hyperparameters.inference == "adaptive_filter"


def test_two_commands_are_the_make_targets():
    text = README.read_text()
    makefile = (README.parent / "Makefile").read_text()
    ci = (README.parent / ".ci" / "run").read_text()
    assert "make demo" in text and "make test" in text
    assert re.search(r"^demo:", makefile, flags=re.M) and re.search(r"^test:", makefile, flags=re.M)
    assert "torch==2.13.0" in makefile
    assert "make test" in ci


def test_extending_example_defines_a_working_registered_method(
    tmp_path, monkeypatch, intersection_env, intersection_demos
):
    text = README.read_text().split("## Extending sb3-decil", 1)[1]
    code = re.search(r"```python\n(.*?)```", text, flags=re.S).group(1)
    module = types.ModuleType("readme_extension")  # dataclasses need a module in sys.modules
    monkeypatch.setitem(sys.modules, module.__name__, module)
    exec(compile(code, "README extending", "exec"), module.__dict__)
    huber_bc = module.HuberBC
    spaces = (intersection_env.observation_space, intersection_env.action_space)
    policy = huber_bc(*spaces, delta=0.5, hidden_dim=16, n_layers=2, seed=0)
    log = policy.learn_from_demos(intersection_demos, n_epochs=20)
    assert log[-1]["loss"] < log[0]["loss"]
    policy.save(tmp_path / "huber.safetensors")
    loaded = load_policy(tmp_path / "huber.safetensors")
    assert type(loaded) is huber_bc and loaded.delta == 0.5
    obs = intersection_demos.observations[:5]
    np.testing.assert_array_equal(loaded.predict(obs)[0], policy.predict(obs)[0])
    with pytest.raises(HyperparameterError, match="delta must be > 0"):
        huber_bc(*spaces, delta=0.0)


def test_command_line_section_parses():
    """Every ``sb3-decil`` line under "## Command line" parses (optional [...] parts left out):
    a renamed or removed option fails here."""
    section = README.read_text().split("## Command line", 1)[1]
    match = re.search(r"```bash\n(.*?)```", section, flags=re.S)
    assert match, "README has no bash block under '## Command line'"
    lines = [line for line in match.group(1).splitlines() if line.startswith("sb3-decil ")]
    assert {line.split()[1] for line in lines} == {"demo", "collect", "train", "eval"}
    parser = build_parser()
    for line in lines:
        required = re.sub(r"\[[^\]]*\]", "", line.split("  #", 1)[0])
        args = parser.parse_args(shlex.split(required)[1:])
        assert callable(args.func), line


def test_the_readme_counts_the_pairs_the_robustness_report_counts():
    """The README's "(N of 36)" for DeCIL.robust's configuration is the committed report's, so
    new study cells cannot leave it stale."""
    report = (README.parent / "benchmarks" / "results" / "robustness.md").read_text()
    study = report.split("## The goal (sensor block, every study task)", 1)[1].split("\n## ", 1)[0]
    counted = re.search(r"- \*\*DeCIL-adaptive\*\*: met at (\d+) of (\d+)", study)
    assert counted, "the report has no DeCIL-adaptive verdict on the study tasks"
    section = README.read_text().split("## Under sensor noise", 1)[1]
    assert f"({counted.group(1)} of {counted.group(2)})" in section


README_TABLE_ROWS = {
    "BC": "BC",
    "NoisyBC, noise matched to 1x": "NoisyBC-1.0",
    "BC + moving average": "BC+EMA0.5",
    "DeCIL, one step (the paper)": "DeCIL",
    'DeCIL, `"adaptive_filter"`': "DeCIL-adaptive",
    "RecurrentBC, seed 0 only": "RecurrentBC",
}
"""The README's sensor-noise table: its row labels and the report's method names."""
README_TABLE_TASKS = (
    "intersection",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "coffee-pull-v3",
    "door-open-v3",
    "push-v3",
)


def test_the_readme_sensor_noise_table_is_the_reports():
    """Each number of the README's table (clean / 1x / 2x, the seed mean) is the committed
    report's CSV value, rounded as printed; every row it prints is a row of the report."""
    import csv

    results = README.parent / "benchmarks" / "results" / "robustness.csv"
    means = {
        (row["task"], row["method"], float(row["level"])): float(row["mean_return"])
        for row in csv.DictReader(results.open())
        if row["mode"] == "sensor"
    }
    section = README.read_text().split("## Under sensor noise", 1)[1].split("\n## ", 1)[0]
    printed = [line for line in section.splitlines() if line.startswith("| ") and "---" not in line]
    labels = [line.split(" | ")[0][2:] for line in printed[1:]]
    assert set(labels) <= set(README_TABLE_ROWS), labels
    assert {"BC", "DeCIL, one step (the paper)"} <= set(labels)
    for line, label in zip(printed[1:], labels, strict=True):
        cells = [cell.strip() for cell in line.strip(" |").split("|")[1:]]
        assert len(cells) == len(README_TABLE_TASKS), line
        for task, cell in zip(README_TABLE_TASKS, cells, strict=True):
            for level, shown in zip((0.0, 1.0, 2.0), cell.split(" / "), strict=True):
                key = (task, README_TABLE_ROWS[label], level)
                if shown == "–":
                    assert key not in means, f"{label}, {task} at {level}x has cells now"
                    continue
                digits = 1 if task == "intersection" else 0
                assert shown == f"{means[key]:.{digits}f}", (label, task, level)
