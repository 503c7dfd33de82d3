"""The command line: demo, collect, train, eval."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from sb3_decil import Demos, load_policy
from sb3_decil.cli import EVAL_SEED, main
from sb3_decil.envs import INTERSECTION_ID
from sb3_decil.evaluation import evaluate_under_noise


def test_demo_writes_checkpoints_table_and_plot(tmp_path, capsys):
    out = tmp_path / "demo"
    args = [
        "demo",
        "--out",
        str(out),
        "--n-demos",
        "3",
        "--episodes",
        "4",
        "--n-epochs",
        "20",
        "--no-progress",
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    for row in ("| expert |", "| BC |", "| DeCIL |", "case 1", "case 2", "wall time"):
        assert row in printed
    for name in (
        "demos.npz",
        "bc.safetensors",
        "decil.safetensors",
        "results.md",
        "results.csv",
        "results.png",
    ):
        assert (out / name).stat().st_size > 0, name
    assert (out / "results.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_collect_train_eval_round_trip(tmp_path, capsys):
    demos, policy = tmp_path / "demos.npz", tmp_path / "bc.safetensors"
    assert main(["collect", str(demos), "--n-episodes", "4", "--seed", "1"]) == 0
    assert (
        main(
            [
                "train",
                str(demos),
                "--method",
                "bc",
                "--out",
                str(policy),
                "--n-epochs",
                "3",
                "--kwargs",
                "hidden_dim=16",
                "n_layers=2",
                "--val-episodes",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    assert (
        main(["eval", str(policy), "--episodes", "3", "--env-kwargs", "human=self_centered"]) == 0
    )
    printed = capsys.readouterr().out
    assert "trained BC" in printed and "val_loss" in printed
    assert "BC on sb3_decil/Intersection-v0 (mix noise" in printed
    assert "| 0 | " in printed
    argv = ["train", str(demos), "--method", "BC", "--out", str(policy), "--no-progress"]
    assert main([*argv, "--gradient-steps", "5", "--batch-size", "32"]) == 0
    assert "'epoch': 2, 'steps': 5" in capsys.readouterr().out  # 4 demos: 3 steps per epoch


@pytest.fixture
def bc_checkpoint(tmp_path):
    """A BC checkpoint trained for one epoch on 2 collected demos, via the CLI."""
    demos, policy = tmp_path / "demos.npz", tmp_path / "bc.safetensors"
    main(["collect", str(demos), "--n-episodes", "2"])
    main(
        [
            "train",
            str(demos),
            "--method",
            "BC",
            "--out",
            str(policy),
            "--n-epochs",
            "1",
            "--no-progress",
        ]
    )
    return policy


def test_eval_with_noise_levels_prints_one_row_per_level(bc_checkpoint, capsys):
    policy = bc_checkpoint
    capsys.readouterr()
    args = [
        "eval",
        str(policy),
        "--episodes",
        "2",
        "--noise-levels",
        "0",
        "0.1",
        "0.5",
        "--noise-mode",
        "gaussian",
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "gaussian noise" in printed
    for level in ("| 0 |", "| 0.1 |", "| 0.5 |"):
        assert level in printed


def test_eval_runs_a_decil_checkpoint_in_another_mode_under_sensor_noise(tmp_path, capsys):
    demos, policy = tmp_path / "demos.npz", tmp_path / "decil.safetensors"
    assert main(["collect", str(demos), "--n-episodes", "3"]) == 0
    train = ["train", str(demos), "--out", str(policy), "--n-epochs", "100", "--no-progress"]
    assert main([*train, "--kwargs", "hidden_dim=32", "n_layers=2"]) == 0
    capsys.readouterr()
    noise = ["--noise-levels", "0", "1", "--noise-mode", "gaussian", "--noise-on", "observations"]
    argv = ["eval", str(policy), "--episodes", "4", *noise, "--noise-scale", str(demos)]
    assert main([*argv, "--inference", "adaptive_filter", "one_step"]) == 0
    adaptive, one_step = capsys.readouterr().out.split("\n\n")
    assert adaptive.startswith(
        f"DeCIL, inference=adaptive_filter on {INTERSECTION_ID} (gaussian noise x each dim's "
        "demo std on observations)"
    )
    assert one_step.startswith("DeCIL, inference=one_step on")
    # the numbers of the Python API's sensor-noise evaluation of the same checkpoint and mode
    loaded = load_policy(policy)
    loaded.set_inference("adaptive_filter")
    rows = evaluate_under_noise(
        loaded,
        lambda seed: gym.make(INTERSECTION_ID),
        [0.0, 1.0],
        n_episodes=4,
        seed=EVAL_SEED,
        obs_mode="gaussian",
        act_mode=None,
        obs_std=Demos.load(demos).states().std(axis=0),
    )
    for row in rows:
        assert f"| {row.level:g} | {row.mean_return:.2f} ± {row.sem_return:.2f} |" in adaptive
    # under noise the other mode gives other numbers
    assert f"| 1 | {rows[1].mean_return:.2f} ± {rows[1].sem_return:.2f} |" not in one_step


def test_eval_defaults_to_the_env_train_recorded(tmp_path, capsys):
    rows = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    demos, policy = tmp_path / "pendulum.npz", tmp_path / "bc.safetensors"
    Demos(rows, np.tanh(rows[:, :1]), rows, np.repeat(np.arange(2), 10)).save(demos)
    train = ["train", str(demos), "--method", "BC", "--out", str(policy), "--n-epochs", "1"]
    assert main([*train, "--env", "Pendulum-v1", "--no-progress"]) == 0
    assert load_policy(policy).env_id == "Pendulum-v1"
    capsys.readouterr()
    assert main(["eval", str(policy), "--episodes", "1"]) == 0
    assert "BC on Pendulum-v1 (mix noise" in capsys.readouterr().out
    assert main(["eval", str(policy), "--episodes", "1", "--env", INTERSECTION_ID]) == 2
    assert f"--env {INTERSECTION_ID} does not fit" in capsys.readouterr().err


def test_eval_of_a_file_that_is_not_a_checkpoint_fails_cleanly(tmp_path, capsys):
    bogus = tmp_path / "bogus.safetensors"
    bogus.write_bytes(b"not a checkpoint at all")
    assert main(["eval", str(bogus)]) == 2
    assert "not a readable sb3_decil checkpoint" in capsys.readouterr().err


def test_eval_on_env_with_other_spaces_fails_cleanly(bc_checkpoint, capsys):
    policy = bc_checkpoint
    assert main(["eval", str(policy), "--env", "Pendulum-v1", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "--env Pendulum-v1 does not fit" in err and "does not match" in err


def test_unknown_method_is_refused(tmp_path, capsys):
    demos = tmp_path / "demos.npz"
    assert main(["collect", str(demos), "--n-episodes", "2"]) == 0
    out = tmp_path / "x.safetensors"
    assert main(["train", str(demos), "--method", "ppo", "--out", str(out)]) == 2
    assert "unknown method 'ppo'" in capsys.readouterr().err
    assert not out.exists()


def test_python_dash_m_runs_the_cli():
    result = subprocess.run(
        [sys.executable, "-m", "sb3_decil", "--help"], capture_output=True, text=True, check=True
    )
    for command in ("demo", "collect", "train", "eval"):
        assert command in result.stdout
