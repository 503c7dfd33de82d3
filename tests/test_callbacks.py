"""SB3's own callbacks during ``learn_from_demos`` (sb3_decil.callbacks), and the docs'
callbacks example (docs/guide/training.md)."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from sb3_decil import BC, DeCIL, load_policy
from sb3_decil.callbacks import DemoLearner, NoTrainingEnv, checkpoint_path
from sb3_decil.envs import INTERSECTION_ID
from tests.helpers import TINY

TRAINING_PAGE = Path(__file__).resolve().parents[1] / "docs" / "guide" / "training.md"


class StepRecorder(BaseCallback):
    """A user subclass: records num_timesteps at each step; stops after ``stop_at``."""

    def __init__(self, stop_at: int | None = None) -> None:
        super().__init__()
        self.stop_at = stop_at
        self.timesteps: list[int] = []
        self.rollouts = 0
        self.started = self.ended = False

    def _on_training_start(self) -> None:
        self.started = True
        self.total = self.locals["total_timesteps"]

    def _on_rollout_end(self) -> None:
        self.rollouts += 1

    def _on_step(self) -> bool:
        self.timesteps.append(self.num_timesteps)
        assert set(self.locals["losses"]) >= {"loss"} and self.model.policy is not None
        return self.stop_at is None or self.num_timesteps < self.stop_at

    def _on_training_end(self) -> None:
        self.ended = True


class ActionsAtNewBest(BaseCallback):
    """EvalCallback's ``callback_on_new_best``: the policy's actions on fixed observations
    each time a new best model is saved."""

    def __init__(self, observations: np.ndarray) -> None:
        super().__init__()
        self.observations = observations
        self.actions: list[np.ndarray] = []

    def _on_step(self) -> bool:
        self.actions.append(self.model.policy.predict(self.observations)[0])
        return True


class ConstantReward(gym.Wrapper):
    """Every return is 0, so an EvalCallback sees no improvement after its first evaluation."""

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        return obs, 0.0, terminated, truncated, info


def _policy(env, cls=BC, **kwargs):
    return cls(env.observation_space, env.action_space, seed=0, **TINY, **kwargs)


def test_num_timesteps_counts_gradient_steps_and_events_match(intersection_env, intersection_demos):
    policy = _policy(intersection_env)
    recorder = StepRecorder()
    log = policy.learn_from_demos(intersection_demos, n_epochs=3, batch_size=64, callback=recorder)
    steps = log[-1]["steps"]
    assert steps == 3 * 4  # 200 transitions in batches of 64
    assert recorder.timesteps == list(range(1, steps + 1)) and recorder.n_calls == steps
    assert recorder.total == steps and recorder.rollouts == 3
    assert recorder.started and recorder.ended


def test_a_user_callback_stops_training_mid_epoch(intersection_env, intersection_demos):
    policy = _policy(intersection_env)
    log = policy.learn_from_demos(
        intersection_demos, n_epochs=10, batch_size=64, callback=StepRecorder(stop_at=6)
    )
    assert log[-1]["steps"] == 6 and len(log) == 2


def test_eval_and_checkpoint_callbacks_save_reloadable_models(
    tmp_path, intersection_env, intersection_demos
):
    policy = _policy(intersection_env, DeCIL)
    probe = intersection_demos.observations[:16]
    on_best = ActionsAtNewBest(probe)
    eval_env = make_vec_env(INTERSECTION_ID, n_envs=2, seed=7)
    evaluation = EvalCallback(
        eval_env,
        callback_on_new_best=on_best,
        n_eval_episodes=4,
        eval_freq=20,
        best_model_save_path=str(tmp_path / "best"),
        log_path=str(tmp_path / "eval"),
        verbose=0,
    )
    checkpoints = CheckpointCallback(save_freq=25, save_path=str(tmp_path / "ckpt"))
    log = policy.learn_from_demos(
        intersection_demos,
        n_epochs=25,
        batch_size=50,
        callback=CallbackList([evaluation, checkpoints]),
    )
    assert log[-1]["steps"] == 100
    # Evaluations every 20 gradient steps, logged against num_timesteps.
    np.testing.assert_array_equal(
        np.load(tmp_path / "eval" / "evaluations.npz")["timesteps"], [20, 40, 60, 80, 100]
    )
    best = tmp_path / "best" / "best_model.safetensors"
    assert sorted(p.name for p in (tmp_path / "best").iterdir()) == ["best_model.safetensors"]
    loaded = load_policy(best)
    assert type(loaded) is DeCIL
    np.testing.assert_array_equal(loaded.predict(probe)[0], on_best.actions[-1])
    saved = sorted(p.name for p in (tmp_path / "ckpt").iterdir())
    assert saved == [f"rl_model_{s}_steps.safetensors" for s in (100, 25, 50, 75)]
    final = load_policy(tmp_path / "ckpt" / "rl_model_100_steps.safetensors")
    np.testing.assert_array_equal(final.predict(probe)[0], policy.predict(probe)[0])
    assert evaluation.best_mean_reward > -np.inf


def _intersection() -> gym.Env:
    # module level: a subprocess unpickles it by reference, importing this module (and so
    # registering the env)
    return gym.make(INTERSECTION_ID)


def test_eval_callback_on_a_subprocess_vec_env_warns_of_no_training_env(
    intersection_env, intersection_demos
):
    # SB3 warns when the training env's type differs from the eval env's; there is no training
    # env (the placeholder is a DummyVecEnv), so that warning would be wrong
    policy = _policy(intersection_env)
    eval_env = make_vec_env(_intersection, n_envs=2, seed=7, vec_env_cls=SubprocVecEnv)
    try:
        evaluation = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=5, verbose=0)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            policy.learn_from_demos(intersection_demos, gradient_steps=5, callback=evaluation)
        assert evaluation.last_mean_reward > -np.inf  # it evaluated
    finally:
        eval_env.close()


def test_stop_on_no_model_improvement_inside_eval_callback(intersection_env, intersection_demos):
    policy = _policy(intersection_env)
    eval_env = make_vec_env(lambda: ConstantReward(gym.make(INTERSECTION_ID)), n_envs=1, seed=0)
    stop = StopTrainingOnNoModelImprovement(max_no_improvement_evals=0, min_evals=0)
    evaluation = EvalCallback(eval_env, callback_after_eval=stop, n_eval_episodes=1, eval_freq=5)
    log = policy.learn_from_demos(
        intersection_demos, n_epochs=20, batch_size=64, callback=[evaluation]
    )
    assert log[-1]["steps"] == 10  # first evaluation sets the best; the second one stops


def test_a_wrong_callback_is_refused_before_anything_is_fitted(
    intersection_env, intersection_demos
):
    policy = _policy(intersection_env)
    for bad in (42, "EvalCallback", [StepRecorder(), 3]):
        with pytest.raises(TypeError, match="callback must be an SB3 BaseCallback"):
            policy.learn_from_demos(intersection_demos, n_epochs=1, callback=bad)
    rollout_counter = StopTrainingOnMaxEpisodes(max_episodes=2)
    for bad, message in (
        ([], "callback is an empty list"),
        (StepRecorder, "callback is the class StepRecorder: pass an instance"),
        (StopTrainingOnMaxEpisodes, "the class StopTrainingOnMaxEpisodes"),
        (lambda: None, "called with one argument, each epoch's log entry"),
        (rollout_counter, "StopTrainingOnMaxEpisodes counts rollout episodes"),
        (CallbackList([StepRecorder(), rollout_counter]), "counts rollout episodes"),
    ):
        with pytest.raises(TypeError, match=message):
            policy.learn_from_demos(intersection_demos, n_epochs=1, callback=bad)
    assert not bool(policy.obs_normalizer.fitted)
    # a tuple of callbacks works as a list does
    recorders = (StepRecorder(), StepRecorder())
    policy.learn_from_demos(intersection_demos, n_epochs=1, callback=recorders)
    assert all(recorder.n_calls > 0 for recorder in recorders)


def test_the_epoch_function_still_works(intersection_env, intersection_demos):
    policy = _policy(intersection_env)
    log = policy.learn_from_demos(
        intersection_demos, n_epochs=10, callback=lambda entry: entry["epoch"] < 2
    )
    assert len(log) == 2


def test_a_given_sb3_logger_gets_each_epochs_losses_and_the_evaluations(
    intersection_env, intersection_demos, tmp_path
):
    import csv

    from stable_baselines3.common.logger import configure

    from sb3_decil.callbacks import SB3CallbackHooks

    policy = _policy(intersection_env)
    eval_env = make_vec_env(INTERSECTION_ID, n_envs=1, seed=5)
    evaluation = EvalCallback(eval_env, eval_freq=4, n_eval_episodes=1, verbose=0)
    logger = configure(str(tmp_path), ["csv"])
    hooks = SB3CallbackHooks(evaluation, policy, logger=logger)
    log = policy.learn_from_demos(
        intersection_demos, gradient_steps=8, batch_size=50, callback=hooks
    )
    logger.close()
    with open(tmp_path / "progress.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [float(row["train/loss"]) for row in rows if row["train/loss"]] == pytest.approx(
        [entry["loss"] for entry in log]
    )
    assert sum(1 for row in rows if row.get("eval/mean_reward")) == 2  # at steps 4 and 8


def test_the_learner_seen_by_callbacks():
    policy = BC(gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (2,)), **TINY)
    learner = DemoLearner(policy)
    assert learner.get_env().num_envs == 1 and learner.get_vec_normalize_env() is None
    assert learner.get_env().observation_space == policy.observation_space
    with pytest.raises(RuntimeError, match="no training env to step"):
        NoTrainingEnv(policy.observation_space, policy.action_space).reset()
    assert checkpoint_path("a/best_model") == Path("a/best_model.safetensors")
    assert checkpoint_path("a/rl_model_5_steps.zip") == Path("a/rl_model_5_steps.safetensors")
    assert checkpoint_path("a/mine.safetensors") == Path("a/mine.safetensors")


@pytest.mark.slow
def test_the_docs_callbacks_example_runs(tmp_path, monkeypatch):
    text = TRAINING_PAGE.read_text().split("## Callbacks and progress", 1)[1]
    code = re.search(r"```python\n(.*?)```", text, flags=re.S).group(1)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__readme__"}
    exec(compile(code, "README callbacks", "exec"), namespace)
    assert (tmp_path / "logs" / "best_model.safetensors").is_file()
    assert isinstance(namespace["best"], DeCIL)
