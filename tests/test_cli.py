"""The command line: demo, collect, train, eval."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from sb3_decil import BC, Demos, load_policy, make_expert
from sb3_decil.cli import EVAL_SEED, main
from sb3_decil.envs import ENVS, INTERSECTION_ID
from sb3_decil.evaluation import evaluate_under_noise
from sb3_decil.policies import POLICY_CLASSES
from tests.helpers import rewrite_header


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


def test_demo_reports_the_cases_the_env_registration_declares(tmp_path, capsys, monkeypatch):
    entry = dataclasses.replace(
        ENVS[INTERSECTION_ID], evaluation_cases={"shifted start": {"start": "shifted"}}
    )
    monkeypatch.setitem(ENVS, INTERSECTION_ID, entry)
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--n-demos", "2", "--episodes", "2", "--n-epochs", "1"]
    assert main([*argv, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| method | shifted start |" in printed and "case 1" not in printed
    assert (out / "results.csv").read_text().count(",shifted start,") == 3  # expert, BC, DeCIL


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
    assert "BC on sb3_decil/Intersection-v0 (clean)" in printed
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


def test_export_writes_an_onnx_file_that_acts_as_the_checkpoint(bc_checkpoint, capsys):
    pytest.importorskip("onnx")
    from sb3_decil.deploy import OnnxPolicy  # needs onnxruntime, which the onnx check implies

    assert main(["export", str(bc_checkpoint)]) == 0
    out = bc_checkpoint.with_suffix(".onnx")
    assert f"wrote {out} (BC)" in capsys.readouterr().out
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    native = load_policy(bc_checkpoint).predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(OnnxPolicy(out).predict(obs)[0], native, atol=1e-5)
    assert main(["export", str(bc_checkpoint), "--inference", "filter"]) == 2
    assert "--inference applies to DeCIL" in capsys.readouterr().err
    assert main(["export", str(bc_checkpoint), "--out", str(bc_checkpoint)]) == 2
    assert "is the checkpoint itself" in capsys.readouterr().err
    assert bc_checkpoint.stat().st_size > 0 and load_policy(bc_checkpoint) is not None


def test_eval_runs_an_onnx_export_as_it_runs_its_checkpoint(bc_checkpoint, capsys):
    pytest.importorskip("onnx")
    from sb3_decil.deploy import OnnxPolicy

    assert main(["export", str(bc_checkpoint)]) == 0
    capsys.readouterr()
    noise = ["--episodes", "4", "--noise-levels", "0", "0.2", "--noise-mode", "gaussian"]
    assert main(["eval", str(bc_checkpoint), *noise]) == 0
    native = capsys.readouterr().out
    assert main(["eval", str(bc_checkpoint.with_suffix(".onnx")), *noise]) == 0
    deployed = capsys.readouterr().out
    assert OnnxPolicy(bc_checkpoint.with_suffix(".onnx")).env_id == INTERSECTION_ID  # recorded
    assert deployed.startswith(f"OnnxPolicy (sb3_decil.BC) on {INTERSECTION_ID}")  # its env
    table = lambda printed: [line.split("|")[:4] for line in printed.splitlines()[1:]]  # noqa: E731
    assert table(deployed) == table(native)  # level, mean return +- SEM, success rates
    onnx_file = str(bc_checkpoint.with_suffix(".onnx"))
    assert main(["eval", onnx_file, "--inference", "filter"]) == 2
    assert "runs in the mode it was exported in" in capsys.readouterr().err


def test_export_takes_a_decil_mode(tmp_path, capsys):
    pytest.importorskip("onnx")
    from sb3_decil.deploy import OnnxPolicy

    demos, policy = tmp_path / "demos.npz", tmp_path / "decil.safetensors"
    assert main(["collect", str(demos), "--n-episodes", "2"]) == 0
    train = ["train", str(demos), "--out", str(policy), "--n-epochs", "1", "--no-progress"]
    assert main([*train, "--kwargs", "hidden_dim=8", "n_layers=1"]) == 0
    out = tmp_path / "deployed" / "robust.onnx"
    assert main(["export", str(policy), "--inference", "adaptive_filter", "--out", str(out)]) == 0
    assert "inference=adaptive_filter" in capsys.readouterr().out
    deployed = OnnxPolicy(out)
    assert deployed.info.inference == "adaptive_filter" and deployed.is_recurrent
    assert load_policy(policy).inference == "one_step"  # the checkpoint is untouched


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
    assert "BC on Pendulum-v1 (clean)" in capsys.readouterr().out
    assert main(["eval", str(policy), "--episodes", "1", "--env-kwargs", "g=abc"]) == 2
    assert "(the env ran with --env-kwargs g=abc: check their values)" in capsys.readouterr().err
    levels = ["--noise-levels", "0", "1", "--noise-mode", "gaussian", "--no-progress"]
    assert main(["eval", str(policy), "--episodes", "1", *levels]) == 0
    assert "noise levels" not in capsys.readouterr().err  # no progress bar
    assert main(["eval", str(policy), "--episodes", "1", "--env", INTERSECTION_ID]) == 2
    assert f"--env {INTERSECTION_ID} does not fit" in capsys.readouterr().err


def test_eval_never_imports_a_module_named_by_a_checkpoint(tmp_path, capsys, monkeypatch):
    # gymnasium.make("evilmod:Foo-v0") would import evilmod.py from the working directory
    (tmp_path / "evilmod.py").write_text(
        "import pathlib\npathlib.Path(__file__).with_name('ran').write_text('x')\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    policy = BC(*pendulum_spaces(), seed=0, hidden_dim=8, n_layers=1)
    rows = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    policy.learn_from_demos(
        Demos(rows, np.tanh(rows[:, :1]), rows, np.repeat(np.arange(2), 10)), gradient_steps=1
    )
    policy.save(tmp_path / "saved.safetensors")
    for env_id, message in (
        ("evilmod:Foo-v0", "not a registered env id"),
        ("Nope-v0", "not registered"),
    ):
        # a file another tool wrote (save itself refuses a module:Id env id)
        rewrite_header(tmp_path / "saved.safetensors", tmp_path / "p.safetensors", env_id=env_id)
        assert main(["eval", str(tmp_path / "p.safetensors"), "--episodes", "1"]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "ran").exists()


USER_MODULE = """
import gymnasium as gym
import numpy as np
import torch.nn.functional as F

from sb3_decil import BC
from sb3_decil.envs import EnvEntry, register_env
from sb3_decil.envs.experts import ScriptedExpert


class MeanBC(BC):
    def compute_loss(self, batch, generator):
        loss = F.l1_loss(self.actor(batch.obs), batch.act)
        return loss, {"loss": loss}


class Reach(gym.Env):
    observation_space = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.steps, self.x = 0, self.np_random.uniform(-5, 5, 2).astype(np.float32)
        return self.x.copy(), {}

    def step(self, action):
        self.x = np.clip(self.x + np.clip(action, -1, 1), -10, 10).astype(np.float32)
        self.steps += 1
        distance = float(np.linalg.norm(self.x))
        return self.x.copy(), -distance, False, self.steps >= 10, {"success": distance < 0.5}


class ReachExpert(ScriptedExpert):
    def __init__(self):
        super().__init__(Reach.observation_space, Reach.action_space)

    def act(self, observations):
        return np.clip(-observations, -1.0, 1.0).astype(np.float32)


register_env("{env_id}", f"{__name__}:Reach", EnvEntry(make_expert=ReachExpert))
"""


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    """A module of the user's (a policy class and a registered env with its expert) on sys.path,
    not imported; its registrations are undone after the test."""
    name, env_id = "cli_user_methods", "cli_user/Reach-v0"
    (tmp_path / f"{name}.py").write_text(USER_MODULE.replace("{env_id}", env_id))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    yield name, env_id
    forget_user_module(name, env_id)


def forget_user_module(name: str, env_id: str) -> None:
    """Undo what importing the user module did, as a fresh process would not have it."""
    sys.modules.pop(name, None)
    POLICY_CLASSES.pop(f"{name}.MeanBC", None)
    ENVS.pop(env_id, None)
    gym.registry.pop(env_id, None)


def test_import_finds_a_module_in_the_working_folder_from_the_console_script(
    tmp_path, monkeypatch, capsys
):
    # the sb3-decil script's sys.path starts with its own folder, not the working one
    name, env_id = "cli_cwd_methods", "cli_cwd/Reach-v0"
    (tmp_path / f"{name}.py").write_text(USER_MODULE.replace("{env_id}", env_id))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    try:
        collect = ["collect", "--env", env_id, "demos.npz", "--n-episodes", "2"]
        assert main(["--import", name, *collect]) == 0, capsys.readouterr().err
        assert Demos.load(tmp_path / "demos.npz").env_id == env_id
    finally:
        forget_user_module(name, env_id)


def test_train_and_collect_refuse_a_folder_as_output_before_any_work(tmp_path, capsys, monkeypatch):
    import sb3_decil.trainer as trainer

    folder = tmp_path / "out"
    folder.mkdir()
    demos = tmp_path / "demos.npz"
    assert main(["collect", str(demos), "--n-episodes", "2"]) == 0
    started = []
    monkeypatch.setattr(trainer, "fit", lambda *args, **kwargs: started.append(1))
    train = ["train", str(demos), "--method", "BC", "--out", str(folder), "--n-epochs", "1"]
    assert main([*train, "--no-progress"]) == 2
    assert "it is a folder" in capsys.readouterr().err and not started
    assert main(["collect", str(folder), "--n-episodes", "2"]) == 2
    assert "it is a folder" in capsys.readouterr().err


def test_import_brings_the_users_classes_and_envs_to_every_command(user_module, capsys):
    name, env_id = user_module
    assert main(["collect", "--env", env_id, "demos.npz", "--n-episodes", "2"]) == 2
    assert "no scripted expert" in capsys.readouterr().err  # not imported: unknown
    collect = ["collect", "--env", env_id, "demos.npz", "--n-episodes", "3"]
    assert main(["--import", name, *collect]) == 0
    assert Demos.load("demos.npz").env_id == env_id
    train = ["train", "demos.npz", "--method", f"{name}.MeanBC", "--out", "p.safetensors"]
    train += ["--gradient-steps", "20", "--no-progress", "--kwargs", "hidden_dim=8", "n_layers=1"]
    assert main(["--import", name, *train]) == 0
    forget_user_module(name, env_id)  # each command below is a fresh process
    assert main(["eval", "p.safetensors", "--episodes", "2"]) == 2  # its class not imported
    assert f"import '{name}' first" in capsys.readouterr().err
    assert main(["--import", name, "eval", "p.safetensors", "--episodes", "2"]) == 0
    assert f"MeanBC on {env_id}" in capsys.readouterr().out  # the env the checkpoint records
    assert main(["--import", "no_such_module_here", "eval", "p.safetensors"]) == 2
    assert "cannot import 'no_such_module_here'" in capsys.readouterr().err


def test_train_with_a_module_env_id_records_the_registered_id(user_module, capsys):
    name, env_id = user_module
    collect = ["collect", "--env", env_id, "demos.npz", "--n-episodes", "2"]
    assert main(["--import", name, *collect]) == 0
    forget_user_module(name, env_id)
    args = ["train", "demos.npz", "--method", "BC", "--out", "p.safetensors", "--no-progress"]
    args += ["--env", f"{name}:{env_id}", "--gradient-steps", "5", "--kwargs", "hidden_dim=8"]
    assert main(args) == 0
    assert load_policy("p.safetensors").env_id == env_id  # loads: no module:Id in the file


def pendulum_spaces():
    env = gym.make("Pendulum-v1")
    return env.observation_space, env.action_space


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


def test_cartpole_goes_from_collect_to_eval_without_repeating_the_env(tmp_path, capsys):
    demos, policy = tmp_path / "cartpole.npz", tmp_path / "bc.safetensors"
    assert main(["collect", str(demos), "--env", "CartPole-v1", "--n-episodes", "2"]) == 0
    assert Demos.load(demos).env_id == "CartPole-v1" and Demos.load(demos).discrete_actions
    train = ["train", str(demos), "--method", "BC", "--out", str(policy), "--no-progress"]
    assert main([*train, "--gradient-steps", "3", "--kwargs", "hidden_dim=16"]) == 0
    loaded = load_policy(policy)
    assert loaded.env_id == "CartPole-v1" and loaded.discrete_actions
    capsys.readouterr()
    assert main(["eval", str(policy), "--episodes", "2"]) == 0
    assert "BC on CartPole-v1 (clean)" in capsys.readouterr().out
    assert main(["eval", str(policy), "--episodes", "1", "--noise-levels", "0", "0.1"]) == 0
    assert "BC on CartPole-v1 (mix noise on observations)" in capsys.readouterr().out
    assert main(["eval", str(policy), "--episodes", "1", "--noise-on", "actions"]) == 2
    assert "actions take no noise: use --noise-on observations" in capsys.readouterr().err


def test_train_takes_the_env_its_demos_record(tmp_path, capsys):
    rows = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    demos, policy = tmp_path / "pendulum.npz", tmp_path / "bc.safetensors"
    arrays = (rows, np.tanh(rows[:, :1]), rows, np.repeat(np.arange(2), 10))
    Demos(*arrays, env_id="Pendulum-v1").save(demos)
    train = ["train", str(demos), "--method", "BC", "--out", str(policy), "--n-epochs", "1"]
    assert main([*train, "--no-progress"]) == 0
    assert load_policy(policy).env_id == "Pendulum-v1"
    Demos(*arrays, env_id="Nope-v0").save(demos)
    assert main([*train, "--no-progress"]) == 2
    assert "records the env 'Nope-v0', which is not registered here" in capsys.readouterr().err
    assert main([*train, "--no-progress", "--env", "Pendulum-v1"]) == 0  # --env still decides


def test_a_demos_file_naming_a_module_is_refused_before_any_import(tmp_path, capsys, monkeypatch):
    (tmp_path / "evilmod.py").write_text(
        "import pathlib\npathlib.Path(__file__).with_name('ran').write_text('x')\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    rows = np.zeros((4, 3), np.float32)
    np.savez(
        tmp_path / "evil.npz",
        observations=rows,
        actions=rows[:, :1],
        next_observations=rows,
        episode_index=np.zeros(4, np.int64),
        env_id=np.array("evilmod:Foo-v0"),
    )
    train = ["train", str(tmp_path / "evil.npz"), "--out", str(tmp_path / "p.safetensors")]
    assert main(train) == 2
    assert "module:Id form, which imports a module" in capsys.readouterr().err
    assert not (tmp_path / "ran").exists()


def test_a_policy_trained_in_python_records_the_env_of_its_demos(tmp_path, capsys):
    env = gym.make(INTERSECTION_ID)
    demos = Demos.collect(env, make_expert(INTERSECTION_ID), n_episodes=2, seed=0)
    assert demos.env_id == INTERSECTION_ID
    policy = BC(env.observation_space, env.action_space, seed=0, hidden_dim=8, n_layers=1)
    policy.learn_from_demos(demos, gradient_steps=1)
    policy.save(tmp_path / "bc.safetensors")
    assert load_policy(tmp_path / "bc.safetensors").env_id == INTERSECTION_ID
    assert main(["eval", str(tmp_path / "bc.safetensors"), "--episodes", "1"]) == 0
    assert f"BC on {INTERSECTION_ID}" in capsys.readouterr().out


@pytest.mark.parametrize("mode", ["ou", "outliers"])
def test_eval_takes_the_drifting_and_spiking_sensor_modes(bc_checkpoint, tmp_path, capsys, mode):
    demos = tmp_path / "demos.npz"
    assert main(["collect", str(demos), "--n-episodes", "2"]) == 0
    capsys.readouterr()
    noise = ["--noise-levels", "0", "2", "--noise-mode", mode, "--noise-on", "observations"]
    argv = ["eval", str(bc_checkpoint), "--episodes", "4", *noise, "--noise-scale", str(demos)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    rows = evaluate_under_noise(
        load_policy(bc_checkpoint),
        lambda seed: gym.make(INTERSECTION_ID),
        [0.0, 2.0],
        n_episodes=4,
        seed=EVAL_SEED,
        obs_mode=mode,
        act_mode=None,
        obs_std=Demos.load(demos).states().std(axis=0),
    )
    assert f"({mode} noise x each dim's demo std on observations)" in printed
    for row in rows:
        assert f"| {row.level:g} | {row.mean_return:.2f} ± {row.sem_return:.2f} |" in printed
    assert rows[0].mean_return != rows[1].mean_return  # the noise acts
