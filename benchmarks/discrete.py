"""Our BC and DeCIL against imitation's ``bc.BC`` on the same demos: CartPole-v1 (Discrete
actions) and Intersection (Box actions), return and training time.

Each method trains for the same gradient steps and batch size on the same expert demos (10
episodes of the env's scripted expert, seed 0), for 3 training seeds; every policy is then
evaluated deterministically on the same seeded episodes. Ours use the authors' Intersection
networks (2x64); imitation's ``bc.BC`` its default policy (an SB3 ``ActorCriticPolicy``, 2x32)
and loss (log-likelihood, entropy and L2 terms). Run it where imitation is installed
(``.venv-imitation``); without it, its rows are left out.

    python -m benchmarks.discrete              # writes benchmarks/results/discrete.md
    python -m benchmarks.discrete --quick      # seconds; only to an explicit --out
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from benchmarks.common import RESULTS, machine_line, publish, single_thread
from benchmarks.report import md_head, md_row
from sb3_decil import BC, DeCIL, Demos, make_expert
from sb3_decil.envs import CARTPOLE_ID, INTERSECTION_ID
from sb3_decil.evaluation import evaluate


@dataclass(frozen=True)
class Task:
    env_id: str
    gradient_steps: int
    batch_size: int
    eval_episodes: int


TASKS = (
    Task(CARTPOLE_ID, gradient_steps=2000, batch_size=256, eval_episodes=50),
    Task(INTERSECTION_ID, gradient_steps=2000, batch_size=200, eval_episodes=100),
)
NETWORK = {"hidden_dim": 64, "n_layers": 2}
N_DEMOS = 10
SEEDS = (0, 1, 2)
EVAL_SEED = 10_000


def imitation_transitions(demos: Demos) -> Any:
    """``demos`` as imitation's ``Transitions`` (an episode's last transition is done)."""
    from imitation.data import types

    last = np.append(demos.episode_index[1:] != demos.episode_index[:-1], True)
    return types.Transitions(
        obs=demos.observations,
        acts=demos.actions,
        infos=np.array([{}] * len(demos)),
        next_obs=demos.next_observations,
        dones=last,
    )


def train_ours(cls: type, env: gym.Env, demos: Demos, task: Task, seed: int) -> Any:
    policy = cls(env.observation_space, env.action_space, seed=seed, **NETWORK)
    policy.learn_from_demos(demos, gradient_steps=task.gradient_steps, batch_size=task.batch_size)
    return policy


def train_imitation(env: gym.Env, demos: Demos, task: Task, seed: int) -> Any:
    import tempfile

    from imitation.algorithms import bc
    from imitation.util import logger

    torch.manual_seed(seed)  # bc.BC initializes its default policy from torch's global RNG
    with tempfile.TemporaryDirectory() as folder:
        trainer = bc.BC(
            observation_space=env.observation_space,
            action_space=env.action_space,
            rng=np.random.default_rng(seed),
            demonstrations=imitation_transitions(demos),
            batch_size=task.batch_size,
            custom_logger=logger.configure(folder, ["csv"]),
        )
        trainer.train(n_batches=task.gradient_steps, progress_bar=False, log_interval=10**9)
    return trainer.policy


def has_imitation() -> bool:
    try:
        import imitation.algorithms.bc  # noqa: F401
    except ImportError:
        return False
    return True


def run_task(task: Task, seeds: tuple[int, ...], n_demos: int) -> list[str]:
    env = gym.make(task.env_id)
    demos = Demos.collect(env, make_expert(task.env_id), n_episodes=n_demos, seed=0)
    # imitation's loader refuses batches larger than the data (ours cap them): cap for all
    task = Task(
        task.env_id, task.gradient_steps, min(task.batch_size, len(demos)), task.eval_episodes
    )
    methods = {
        "BC (ours)": lambda seed: train_ours(BC, env, demos, task, seed),
        "DeCIL (ours)": lambda seed: train_ours(DeCIL, env, demos, task, seed),
    }
    if has_imitation():
        methods["imitation bc.BC"] = lambda seed: train_imitation(env, demos, task, seed)
    warm_up = Task(task.env_id, 5, task.batch_size, task.eval_episodes)
    train_ours(BC, env, demos, warm_up, 0)  # torch's one-off start-up stays out of the timings
    expert = evaluate(make_expert(task.env_id), task.env_id, task.eval_episodes, seed=EVAL_SEED)
    lines = [
        f"## {task.env_id} ({env.action_space})",
        "",
        f"{n_demos} expert demos ({len(demos)} transitions), {task.gradient_steps} gradient steps "
        f"of {task.batch_size}, {len(seeds)} training seed(s); return over {task.eval_episodes} "
        f"episodes from seed {EVAL_SEED}, mean ± SEM over the seeds' means.",
        "",
        *md_head("method", "return", "per seed", "training time [s]"),
        md_row("expert", f"{expert.mean:.2f}", "", ""),
    ]
    for name, train in methods.items():
        returns, times = [], []
        for seed in seeds:
            start = time.perf_counter()
            policy = train(seed)
            times.append(time.perf_counter() - start)
            returns.append(evaluate(policy, task.env_id, task.eval_episodes, seed=EVAL_SEED).mean)
        sem = np.std(returns, ddof=1) / np.sqrt(len(returns)) if len(returns) > 1 else np.nan
        lines.append(
            md_row(
                name,
                f"{np.mean(returns):.2f} ± {sem:.2f}",
                ", ".join(f"{r:.2f}" for r in returns),
                f"{np.mean(times):.1f}",
            )
        )
    return [*lines, ""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="default: results/, not --quick")
    parser.add_argument("--quick", action="store_true", help="1 seed, 20 steps, 2 episodes")
    args = parser.parse_args()
    single_thread()
    tasks, seeds, n_demos = TASKS, SEEDS, N_DEMOS
    if args.quick:
        tasks = tuple(Task(t.env_id, 20, t.batch_size, 2) for t in TASKS)
        seeds, n_demos = (0,), 2
    elif args.out is None:
        args.out = RESULTS / "discrete.md"
    lines = ["# Discrete and Box actions: our BC and DeCIL against imitation's bc.BC", ""]
    if not has_imitation():
        lines += ["imitation is not installed here: its rows are missing.", ""]
    for task in tasks:
        lines += run_task(task, seeds, n_demos)
    lines += [
        "Command: `python -m benchmarks.discrete` (in `.venv-imitation`).",
        "",
        machine_line(),
        "",
    ]
    publish("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
