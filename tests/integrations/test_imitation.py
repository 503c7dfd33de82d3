"""sb3_decil inside the real imitation library (1.0.1 on its own pins: the CI compat job).

Acceptance: imitation's ``bc.BC`` and our ``ImitationTrainer`` on the same expert rollouts;
``SimpleDAggerTrainer`` around DeCIL for four rounds; DAgger's save/restore; every row of the
issue's table that involves imitation. Skipped where imitation is not installed (the main
venv, whose gymnasium MetaWorld needs is too new for imitation's pins).
"""

from __future__ import annotations

import pickle
import re
import tempfile
from importlib.metadata import version
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("imitation")

import datasets  # noqa: E402  (installed with imitation)
from imitation.algorithms import bc, dagger  # noqa: E402
from imitation.algorithms.base import make_data_loader  # noqa: E402
from imitation.data import rollout, types  # noqa: E402
from imitation.data.wrappers import RolloutInfoWrapper  # noqa: E402
from imitation.util import logger as imitation_logger  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.policies import BasePolicy  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

from sb3_decil import BC, DeCIL, Demos, DemosError, IntersectionExpert  # noqa: E402
from sb3_decil.envs import CARTPOLE_ID, INTERSECTION_ID, CartPoleExpert  # noqa: E402
from sb3_decil.errors import SpaceMismatchError  # noqa: E402
from sb3_decil.integrations.imitation import (  # noqa: E402
    ImitationTrainer,
    RecordExecutedActions,
    reconstruct_dagger_trainer,
)
from tests.helpers import POLICY_FACTORIES, SUPERVISED_POLICIES, TINY  # noqa: E402

IMITATION_PAGE = Path(__file__).resolve().parents[2] / "docs" / "guide" / "imitation.md"

"""DeCIL and every baseline of the paper (the harness's later methods, e.g. MOReL with its PPO
inner loop, cost seconds per call and are not bc.BC stand-ins)."""

DECIL_RETURN = 14.0
"""What DeCIL (hidden_dim 64, 1500 steps of 64) trained by ImitationTrainer on 12 expert
rollouts must reach on Intersection case 1 (measured 15.07 over 50 episodes; the expert ~15,
imitation's own bc.BC with its default policy and the same 1500 steps 12.80, a policy that
does not move ~ -0.5)."""

pytestmark = pytest.mark.filterwarnings("ignore:keys will default to True:DeprecationWarning")
datasets.disable_progress_bars()  # imitation saves DAgger's demos through HF datasets


def rollout_venv(seed: int, n_envs: int = 4) -> DummyVecEnv:
    """Intersection in imitation's recommended wrapper, seeded."""
    venv = DummyVecEnv(
        [lambda: RolloutInfoWrapper(gym.make(INTERSECTION_ID)) for _ in range(n_envs)]
    )
    venv.seed(seed)
    return venv


def mean_return(policy, seed: int = 100, n_episodes: int = 50) -> float:
    venv = make_vec_env(INTERSECTION_ID, n_envs=5, seed=seed)
    return float(evaluate_policy(policy, venv, n_eval_episodes=n_episodes)[0])


def quiet_logger(folder: Path) -> imitation_logger.HierarchicalLogger:
    """imitation's logger writing a CSV under ``folder`` (not the temp folder, no stdout)."""
    return imitation_logger.configure(folder, ["csv"])


@pytest.fixture(scope="module")
def trajectories():
    """12 expert TrajectoryWithRew of 20 steps from rollout.rollout (the table's row 3)."""
    return rollout.rollout(
        IntersectionExpert(seed=0),
        rollout_venv(0),
        rollout.make_sample_until(min_episodes=10),
        rng=np.random.default_rng(0),
    )


def make_trainer(tmp_path, policy=None, **kwargs) -> ImitationTrainer:
    env = gym.make(INTERSECTION_ID)
    return ImitationTrainer(
        observation_space=env.observation_space,
        action_space=env.action_space,
        rng=np.random.default_rng(0),
        policy=policy,
        custom_logger=quiet_logger(tmp_path / "log"),
        **kwargs,
    )


def spaces():
    env = gym.make(INTERSECTION_ID)
    return env.observation_space, env.action_space


def their_bc(folder: Path, trajectories, **kwargs) -> bc.BC:
    """imitation's own bc.BC on Intersection, logging a CSV under ``folder``."""
    obs_space, act_space = spaces()
    return bc.BC(
        observation_space=obs_space,
        action_space=act_space,
        rng=np.random.default_rng(0),
        demonstrations=trajectories,
        custom_logger=quiet_logger(folder),
        **kwargs,
    )


# ---------------------------------------------------------------------- acceptance
@pytest.mark.slow
def test_imitation_bc_and_our_trainer_learn_from_the_same_rollouts(tmp_path, trajectories):
    obs_space, act_space = spaces()
    torch.manual_seed(0)  # imitation's default policy is initialized from torch's global RNG
    theirs = their_bc(tmp_path / "theirs", trajectories)
    theirs.train(n_batches=1500, progress_bar=False, log_interval=500)
    policy = DeCIL(obs_space, act_space, seed=0, hidden_dim=64)
    ours = make_trainer(tmp_path, policy, demonstrations=trajectories, batch_size=64)
    assert ours.train(n_batches=1500, progress_bar=False, log_interval=500) is None  # as bc.BC
    assert ours.training_log[-1]["steps"] == 1500 and ours.policy is policy
    their_return, our_return = mean_return(theirs.policy), mean_return(policy)
    print(f"imitation bc.BC: {their_return:.2f}, ImitationTrainer(DeCIL): {our_return:.2f}")
    their_losses = _csv_column(tmp_path / "theirs" / "progress.csv", "bc/loss")
    assert their_losses[-1] < their_losses[0] and their_return > 5.0  # it trains
    assert our_return >= DECIL_RETURN


@pytest.mark.slow
def test_simple_dagger_around_decil_improves_on_round_0(tmp_path, trajectories):
    obs_space, act_space = spaces()
    logger = quiet_logger(tmp_path / "log")
    policy = DeCIL(obs_space, act_space, seed=0, hidden_dim=64)
    trainer = ImitationTrainer(
        observation_space=obs_space,
        action_space=act_space,
        rng=np.random.default_rng(0),
        policy=policy,
        batch_size=64,
        custom_logger=logger,
    )
    trainer_dagger = dagger.SimpleDAggerTrainer(
        venv=RecordExecutedActions(rollout_venv(1)),
        scratch_dir=tmp_path / "dagger",
        expert_policy=IntersectionExpert(seed=1),  # as it is: the table's row 2
        rng=np.random.default_rng(1),
        bc_trainer=trainer,
        expert_trajs=trajectories[:4],
        beta_schedule=dagger.LinearBetaSchedule(3),  # beta 1, 2/3, 1/3, 0
        custom_logger=logger,
    )
    returns, learner_rows = [], []
    for _ in range(4):  # one round per call: each collects >= 80 steps
        trainer_dagger.train(
            80,
            rollout_round_min_episodes=4,
            rollout_round_min_timesteps=80,
            bc_train_kwargs={"n_batches": 600, "progress_bar": False},
        )
        returns.append(mean_return(policy, n_episodes=100))
        executed = trainer.demonstrations.action_executed
        learner_rows.append(0 if executed is None else int((~executed).sum()))
    print(f"DAgger returns by round: {[round(r, 2) for r in returns]}, learner rows {learner_rows}")
    assert trainer_dagger.round_num == 4
    assert learner_rows[0] == 0 and learner_rows[1] > 0 and learner_rows[3] > learner_rows[2]
    assert returns[-1] >= returns[0]  # measured 14.87, 15.46, 15.42, 15.60
    # The executed flags are right: on Intersection the robot moves by the clipped action.
    demos = trainer.demonstrations
    moved = demos.next_observations[:, :2] - demos.observations[:, :2]
    clipped = demos.actions / np.maximum(1.0, np.linalg.norm(demos.actions, axis=1))[:, None]
    mismatch = np.linalg.norm(moved - clipped, axis=1)
    assert mismatch[demos.action_executed].max() < 1e-4
    assert np.median(mismatch[~demos.action_executed]) > 0.05
    # Save and restore, then one more round.
    trainer_dagger.save_trainer()
    with pytest.raises(pickle.UnpicklingError):  # imitation's own restore under torch >= 2.6
        dagger.reconstruct_trainer(tmp_path / "dagger", rollout_venv(2), custom_logger=logger)
    restored = reconstruct_dagger_trainer(tmp_path / "dagger", rollout_venv(2), logger)
    assert isinstance(restored.bc_trainer, ImitationTrainer) and restored.round_num == 4
    probe = demos.observations[:8]
    np.testing.assert_array_equal(restored.policy.predict(probe)[0], policy.predict(probe)[0])
    restored.train(
        20,
        rollout_round_min_episodes=1,
        rollout_round_min_timesteps=20,
        bc_train_kwargs={"n_batches": 5, "progress_bar": False},
    )
    assert restored.round_num == 5 and restored.bc_trainer.logger is logger


@pytest.mark.slow
@pytest.mark.parametrize("method", [BC, DeCIL])
def test_imitations_cartpole_bc_and_dagger_workflow_runs_through_the_trainer(tmp_path, method):
    """imitation's BC and DAgger tutorials on CartPole (Discrete actions) with our trainer in
    place of bc.BC and a scripted expert in place of their PPO. Measured (seed 0): untrained
    ~9, after training 500 (BC) and 477 (DeCIL), after DAgger 500 (both)."""
    rng = np.random.default_rng(0)
    venv = make_vec_env(CARTPOLE_ID, n_envs=4, seed=0, wrapper_class=RolloutInfoWrapper)
    expert = CartPoleExpert()
    rollouts = rollout.rollout(expert, venv, rollout.make_sample_until(min_episodes=8), rng=rng)
    transitions = rollout.flatten_trajectories(rollouts)
    policy = method(venv.observation_space, venv.action_space, seed=0, hidden_dim=64, n_layers=2)
    trainer = ImitationTrainer(
        observation_space=venv.observation_space,
        action_space=venv.action_space,
        rng=rng,
        policy=policy,
        demonstrations=transitions,
        batch_size=256,
        custom_logger=quiet_logger(tmp_path / "log"),
    )
    eval_venv = make_vec_env(CARTPOLE_ID, n_envs=4, seed=100)
    with pytest.warns(UserWarning, match="not trained yet"):  # the tutorial evaluates it first
        before, _ = evaluate_policy(trainer.policy, eval_venv, 8)
    trainer.train(n_batches=2000, progress_bar=False)
    after, _ = evaluate_policy(trainer.policy, eval_venv, 20)
    assert trainer.demonstrations.discrete_actions
    assert before < 100 and after >= 450, (before, after)
    dagger_trainer = dagger.SimpleDAggerTrainer(
        venv=RecordExecutedActions(venv),
        scratch_dir=tmp_path / "dagger",
        expert_policy=expert,
        bc_trainer=trainer,
        rng=rng,
        beta_schedule=dagger.LinearBetaSchedule(2),
        custom_logger=trainer.logger,
    )
    dagger_trainer.train(
        3000,
        rollout_round_min_episodes=2,
        rollout_round_min_timesteps=1000,
        bc_train_kwargs={"n_batches": 300, "progress_bar": False},
    )
    executed = trainer.demonstrations.action_executed
    assert dagger_trainer.round_num >= 2 and executed is not None and (~executed).any()
    reward, _ = evaluate_policy(dagger_trainer.policy, eval_venv, 20)
    print(f"{method.__name__}: untrained {before:.1f}, BC {after:.1f}, DAgger {reward:.1f}")
    assert reward >= 450


def test_low_level_dagger_trainer_rounds(tmp_path):
    obs_space, act_space = spaces()
    trainer = make_trainer(tmp_path, BC(obs_space, act_space, seed=0, **TINY), batch_size=16)
    venv = RecordExecutedActions(rollout_venv(3, n_envs=2))
    low_level = dagger.DAggerTrainer(
        venv=venv,
        scratch_dir=tmp_path / "dagger",
        rng=np.random.default_rng(0),
        bc_trainer=trainer,
        beta_schedule=dagger.LinearBetaSchedule(1),
        custom_logger=trainer.logger,
    )
    for _ in range(2):
        collector = low_level.create_trajectory_collector()
        rollout.generate_trajectories(
            IntersectionExpert(seed=0),
            collector,
            rollout.make_sample_until(min_episodes=2),
            rng=np.random.default_rng(0),
            deterministic_policy=True,
        )
        low_level.extend_and_update({"n_epochs": 1, "progress_bar": False})
    assert low_level.round_num == 2 and len(trainer.demonstrations) == 80
    assert (~trainer.demonstrations.action_executed).sum() > 0  # round 1 has beta 0


# ---------------------------------------------------------------------- the table
def test_row_imitation_bc_with_our_policy_names_the_trainer(tmp_path, trajectories):
    trainer = their_bc(tmp_path, trajectories, policy=DeCIL(*spaces(), **TINY))
    with pytest.raises(NotImplementedError, match="ImitationTrainer, a drop-in for bc.BC"):
        trainer.train(n_epochs=1, progress_bar=False)


def test_row_experts_are_sb3_policies_for_imitation(trajectories):
    assert isinstance(IntersectionExpert(), BasePolicy)
    assert len(trajectories) >= 10 and all(len(t) == 20 for t in trajectories)
    assert all(t.terminal for t in trajectories)


def test_row_learn_from_demos_takes_imitation_objects(trajectories):
    obs_space, act_space = spaces()
    transitions = rollout.flatten_trajectories(trajectories)
    for data in (trajectories, transitions):
        policy = BC(obs_space, act_space, seed=0, **TINY)
        log = policy.learn_from_demos(data, n_epochs=1, val_demos=data)
        assert log[-1]["steps"] == 1 and "val_loss" in log[-1]
    demos = Demos.from_imitation(trajectories)
    np.testing.assert_allclose(
        demos.episode_returns(), [t.rews.sum() for t in trajectories], rtol=1e-5
    )


def test_row_unterminated_trajectories_stay_separate_episodes(trajectories):
    cut = [
        types.Trajectory(obs=t.obs[:11], acts=t.acts[:10], infos=None, terminal=False)
        for t in trajectories[:4]
    ]
    transitions = rollout.flatten_trajectories(cut)
    assert not transitions.dones.any()
    demos = Demos.from_imitation(transitions)
    assert demos.n_episodes == 4 and len(demos) == 40


def test_row_imitation_installs_on_its_own_pins():
    import imitation.algorithms.dagger  # noqa: F401  (needs datasets and jsonpickle)

    assert version("imitation") == "1.0.1"
    print(
        "resolved:",
        {p: version(p) for p in ("imitation", "gymnasium", "stable-baselines3", "torch")},
    )


# ---------------------------------------------------------------------- ImitationTrainer API
def test_every_policy_trains_in_the_trainer_and_rolls_out(tmp_path, trajectories):
    obs_space, act_space = spaces()
    for name in SUPERVISED_POLICIES:
        factory = POLICY_FACTORIES[name]
        trainer = make_trainer(
            tmp_path / name, factory(obs_space, act_space, seed=0, **TINY), batch_size=50
        )
        trainer.set_demonstrations(trajectories[:3])
        trainer.train(n_batches=2, progress_bar=False)
        trajs = rollout.rollout(
            trainer.policy,
            rollout_venv(5, n_envs=1),
            rollout.make_sample_until(min_episodes=1),
            rng=np.random.default_rng(0),
        )
        assert len(trajs[0]) == 20, name


def test_imitation_rollouts_carry_a_filter_state_and_restart_it(trajectories):
    """rollout.rollout passes predict's state back and its dones as episode_start, so a DeCIL
    filter runs in imitation exactly as per-episode sequential predict calls."""
    policy = DeCIL(*spaces(), inference="filter", seed=0, **TINY)
    policy.learn_from_demos(trajectories, n_epochs=50)
    trajs = rollout.rollout(
        policy,
        rollout_venv(7, n_envs=2),
        rollout.make_sample_until(min_episodes=3),
        rng=np.random.default_rng(0),
        deterministic_policy=True,
    )
    gap = 0.0
    for traj in trajs:
        state, actions, stateless = None, [], []
        for t, obs in enumerate(traj.obs[:-1]):
            action, state = policy.predict(obs, state, episode_start=np.array(t == 0))
            actions.append(action)
            stateless.append(policy.predict(obs)[0])
        np.testing.assert_allclose(traj.acts, actions, rtol=1e-5, atol=1e-6)
        gap = max(gap, float(np.abs(np.subtract(actions, stateless)).max()))
    assert gap > 1e-3  # the filter's memory changes the actions, so the check above can fail


def test_demonstrations_in_every_form_imitation_accepts(tmp_path, trajectories):
    transitions = rollout.flatten_trajectories(trajectories)
    loader = make_data_loader(transitions, 32)
    n = len(transitions)
    forms = {
        "trajectories": trajectories,
        "trajectories as a generator": (t for t in trajectories),
        "transitions": transitions,
        "data loader": loader,
        "dict batches": list(loader),
        "dict batches as a generator": iter(list(loader)),
    }
    for name, data in forms.items():
        demos = Demos.from_imitation(data)
        expected = n - n % 32 if "batches" in name else n  # the loader drops the last batch
        assert len(demos) == expected, name
        if "batches" not in name:
            assert demos.n_episodes == len(trajectories), name
    obs_space, act_space = spaces()
    trainer = make_trainer(tmp_path, BC(obs_space, act_space, **TINY), demonstrations=loader)
    assert len(trainer.demonstrations) == n
    demos = Demos.from_imitation(trajectories)
    trainer.set_demonstrations(demos)
    assert trainer.demonstrations is demos
    minimal = types.TransitionsMinimal(
        obs=transitions.obs, acts=transitions.acts, infos=transitions.infos
    )
    with pytest.raises(DemosError, match="TransitionsMinimal have no next_obs"):
        Demos.from_imitation(minimal)
    # a loader over them (imitation's own collate raises KeyError: 'next_obs' on one)
    minimal_loader = make_data_loader(minimal, batch_size=32)
    with pytest.raises(DemosError, match="TransitionsMinimal have no next_obs"):
        trainer.set_demonstrations(minimal_loader)
    assert trainer.demonstrations is demos  # kept
    with pytest.raises(DemosError, match="no \\['next_obs'\\]"):
        Demos.from_imitation([{"obs": transitions.obs, "acts": transitions.acts}])
    with pytest.raises(DemosError, match="empty"):
        Demos.from_imitation([])
    with pytest.raises(DemosError, match="pass a list of Trajectories"):
        Demos.from_imitation(trajectories[0])
    with pytest.raises(DemosError, match="expected imitation Transitions"):
        trainer.set_demonstrations(5)


def test_train_arguments_callbacks_and_logging(tmp_path, trajectories):
    obs_space, act_space = spaces()
    trainer = make_trainer(
        tmp_path, BC(obs_space, act_space, seed=0, **TINY), demonstrations=trajectories[:2]
    )
    with pytest.raises(ValueError, match="exactly one of `n_epochs` and `n_batches`"):
        trainer.train(progress_bar=False)
    with pytest.raises(ValueError, match="exactly one of `n_epochs` and `n_batches`"):
        trainer.train(n_epochs=1, n_batches=1, progress_bar=False)
    calls = {"batch": 0, "epoch": 0}
    assert trainer.training_log == []
    trainer.train(
        n_batches=7,  # 40 transitions in batches of 32: 2 per epoch
        on_batch_end=lambda: calls.__setitem__("batch", calls["batch"] + 1),
        on_epoch_end=lambda: calls.__setitem__("epoch", calls["epoch"] + 1),
        log_interval=3,
        log_rollouts_venv=rollout_venv(9, n_envs=1),
        log_rollouts_n_episodes=1,
        progress_bar=False,
    )
    assert trainer.training_log[-1]["steps"] == 7 and calls == {"batch": 7, "epoch": 3}
    rows = _csv_rows(tmp_path / "log" / "progress.csv")
    assert [int(float(r["bc/batch"])) for r in rows] == [0, 3, 6]
    assert [int(float(r["bc/epoch"])) for r in rows] == [0, 1, 3]
    assert [int(float(r["bc/samples_so_far"])) for r in rows] == [
        32,
        32 + 8 + 32 + 8,
        32 * 4 + 8 * 3,
    ]
    assert rows[1]["batch_size"] == "8" and float(rows[0]["bc/l2_norm"]) > 0
    assert float(rows[0]["rollout/return_mean"]) == pytest.approx(
        float(rows[0]["rollout/return_max"])
    )
    assert all(float(r["bc/loss"]) > 0 for r in rows)
    trainer.train(n_epochs=1, progress_bar=False, reset_tensorboard=True)
    assert trainer._tensorboard_step == 1


def test_constructor_refuses_what_does_not_apply(tmp_path, trajectories):
    obs_space, act_space = spaces()
    for rng in (0, None):  # once accepted, then an AttributeError inside train
        with pytest.raises(TypeError, match="rng must be a numpy Generator"):
            ImitationTrainer(observation_space=obs_space, action_space=act_space, rng=rng)
    with pytest.raises(TypeError, match="RecordExecutedActions wraps an SB3 VecEnv"):
        RecordExecutedActions(gym.make(INTERSECTION_ID))
    with pytest.raises(ValueError, match="does not take \\['ent_weight'\\]"):
        make_trainer(tmp_path, ent_weight=1e-3)
    with pytest.raises(ValueError, match="minibatch_size must be None or batch_size"):
        make_trainer(tmp_path, batch_size=32, minibatch_size=16)
    with pytest.raises(TypeError, match="use imitation's own bc.BC"):
        make_trainer(tmp_path, policy=torch.nn.Linear(4, 2))
    other = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    with pytest.raises(SpaceMismatchError, match="differ from the given ones"):
        make_trainer(tmp_path, policy=BC(other, act_space, **TINY))
    assert isinstance(make_trainer(tmp_path).policy, DeCIL)  # the default policy
    trainer = make_trainer(tmp_path)
    assert isinstance(trainer, bc.BC)
    with pytest.raises(RuntimeError, match="no demonstrations"):
        trainer.train(n_epochs=1)
    trainer.set_demonstrations(trajectories)
    with pytest.raises(ValueError, match="n_batches must be an integer >= 1, got 2.5"):
        trainer.train(n_batches=2.5)
    with pytest.raises(SpaceMismatchError):
        trainer.set_demonstrations(
            Demos.from_arrays(np.zeros((3, 3)), np.zeros((3, 2)), np.zeros((3, 3)))
        )


def test_the_trainer_pickles_without_its_logger(tmp_path, trajectories):
    obs_space, act_space = spaces()
    trainer = make_trainer(
        tmp_path, BC(obs_space, act_space, seed=0, **TINY), demonstrations=trajectories[:2]
    )
    trainer.train(n_batches=2, progress_bar=False)
    restored = pickle.loads(pickle.dumps(trainer))
    assert restored._logger is None  # made on first use, or set by DAgger
    probe = trajectories[0].obs[:5]
    np.testing.assert_array_equal(
        restored.policy.predict(probe)[0], trainer.policy.predict(probe)[0]
    )
    assert len(restored.demonstrations) == 40


# ---------------------------------------------------------------------- the docs' example
@pytest.mark.slow
def test_the_docs_dagger_example_runs(tmp_path, monkeypatch, capsys):
    """The DAgger block of docs/guide/imitation.md (the README's imitation example moved there;
    its budget is a smoke run's: 200 + 2 x 100 batches of DeCIL 2x32)."""
    text = IMITATION_PAGE.read_text().split("## DAgger", 1)[1]
    code = re.search(r"```python[^\n]*\n(.*?)```", text, flags=re.S).group(1)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # imitation's default logger folder
    exec(compile(code, "docs imitation", "exec"), {"__name__": "__readme__"})
    printed = capsys.readouterr().out
    mean = float(re.search(r"DeCIL after DAgger: (-?[\d.]+)", printed).group(1))
    print(f"the docs' DAgger example: {mean:.2f}")
    assert mean > 10.0  # measured 17.52 over its 8 episodes; a policy that does not move ~ -0.5
    assert not list(tmp_path.glob("imitation-*"))  # the logger it configures is used everywhere
    assert (tmp_path / "logs" / "progress.csv").exists()


def _csv_rows(path: Path) -> list[dict[str, str]]:
    import csv

    with open(path) as handle:
        return list(csv.DictReader(handle))


def _csv_column(path: Path, key: str) -> list[float]:
    return [float(row[key]) for row in _csv_rows(path) if row.get(key)]
