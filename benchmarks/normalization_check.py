"""Why the paper's normalization does or does not break BC on MetaWorld (one task, one seed).

1. Weight decay on dead inputs: BC (paper normalization) trained for several epoch budgets; for
   each, the largest first-layer weight on the dims that are exactly constant in the demos and
   the mean |action change| when those dims get N(0, 1e-4) noise on held-out states.
2. Near-constant dims: the same BC trained for ``--epochs`` on demos whose constant dims are
   jittered with N(0, std) for each std in ``--jitters`` (and DeCIL with the paper's settings,
   ``--methods BC DeCIL``), evaluated under mix noise.
3. Sensitivity to the dead dims under the default normalization (``--sections sensitivity``):
   each of ``--sensitivity-methods`` trained as in ``metaworld_noise.py`` (standard
   normalization), then the mean |action change| on held-out states when the mix perturbation
   ``x <- (1 - n) x + n s`` (``s`` a sample of the observation space) hits only the dims that
   are constant in the demos, or only the others.

    python benchmarks/normalization_check.py [--task drawer-close-v3] [--epochs 1500]
    python benchmarks/normalization_check.py --sections sensitivity --sensitivity-methods BC NoisyBC

Results are printed as markdown (see benchmarks/results/metaworld_noise_notes.md).
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch

SECTIONS = ("decay", "jitter", "sensitivity")


def main() -> None:
    from metaworld_noise import DATA_DIR, METHODS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="drawer-close-v3")
    parser.add_argument("--budgets", type=int, nargs="*", default=[1, 50, 300, 1500])
    parser.add_argument("--epochs", type=int, default=1500)
    parser.add_argument("--jitters", type=float, nargs="*", default=[1e-6])
    parser.add_argument("--methods", nargs="*", default=["BC"], choices=["BC", "DeCIL"])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--levels", type=float, nargs="*", default=[0.0, 1e-4, 5e-4, 2e-3])
    parser.add_argument(
        "--sections", nargs="*", default=["decay", "jitter"], choices=SECTIONS, help="what to run"
    )
    parser.add_argument(
        "--sensitivity-methods", nargs="*", default=["BC", "NoisyBC"], choices=METHODS
    )
    parser.add_argument("--sensitivity-level", type=float, default=3e-2)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)

    from sb3_decil.envs.metaworld import collect_metaworld_demos, make_metaworld_env

    demos = collect_metaworld_demos(args.task, n_episodes=10, seed=0, data_dir=DATA_DIR)
    train, val = demos.split(val_episodes=2)
    dead = np.flatnonzero(demos.states().std(axis=0) < 1e-6)
    env = make_metaworld_env(args.task, seed=0)
    print(f"{args.task}: {len(dead)} of {demos.obs_dim} dims are constant in the demos\n")

    if "decay" in args.sections:
        weight_decay_table(args, train, val, dead, env)
    if "jitter" in args.sections:
        jitter_table(args, train, val, env)
    if "sensitivity" in args.sections:
        sensitivity_table(args, train, val, dead, env)


def weight_decay_table(args, train, val, dead, env) -> None:
    from sb3_decil import BC

    print("| epochs | max first-layer weight on dead dims | mean on live dims | action change |")
    print("|---|---|---|---|")
    rng = np.random.default_rng(0)
    obs = val.observations[:200]
    noisy = obs.copy()
    noisy[:, dead] += 1e-4 * rng.normal(size=(len(obs), len(dead)))
    for epochs in args.budgets:
        policy = BC(env.observation_space, env.action_space, normalization="paper", seed=0)
        policy.learn_from_demos(train, n_epochs=epochs)
        weights = policy.actor.hidden[0].weight.detach().cpu().numpy()
        change = np.abs(policy.predict(noisy.astype(np.float32))[0] - policy.predict(obs)[0]).mean()
        live = np.delete(weights, dead, axis=1)
        print(
            f"| {epochs} | {np.abs(weights[:, dead]).max():.2g} | {np.abs(live).mean():.3f} | {change:.2f} |"
        )


def jitter_table(args, train, val, env) -> None:
    from metaworld_noise import Cell, jitter_dead_dims, make_policy

    from sb3_decil.envs.metaworld import make_metaworld_env
    from sb3_decil.evaluation import evaluate_under_noise

    print(
        f"\nPaper normalization, dead dims jittered with N(0, std), {args.epochs} epochs, mix "
        f"noise, {args.episodes} episodes (DeCIL with the paper's settings for the task):\n"
    )
    print("| method | jitter std | " + " | ".join(f"{lv:g}" for lv in args.levels) + " |")
    print("|---|---|" + "---|" * len(args.levels))
    for std in args.jitters:
        jittered, _ = jitter_dead_dims(train, val, seed=0, std=std)
        for method in args.methods:
            cell = Cell(args.task, method, "paper-jittered", seed=0)
            policy = make_policy(cell, env.observation_space, env.action_space)
            policy.learn_from_demos(jittered, n_epochs=args.epochs)
            rows = evaluate_under_noise(
                policy,
                lambda seed: make_metaworld_env(args.task, seed=seed),
                args.levels,
                n_episodes=args.episodes,
                seed=100_000,
            )
            print(
                f"| {method} | {std:g} | "
                + " | ".join(f"{r.mean_return:.0f} ({r.success_final:.2f})" for r in rows)
                + " |",
                flush=True,
            )


def sensitivity_table(args, train, val, dead, env) -> None:
    from metaworld_noise import Cell, make_policy

    level = args.sensitivity_level
    space = env.observation_space
    space.seed(0)
    obs = val.observations[:500]
    mixed = (1 - level) * obs + level * np.stack([space.sample() for _ in obs])
    on_dead, on_live = obs.copy(), obs.copy()
    on_dead[:, dead] = mixed[:, dead]
    live = np.setdiff1d(np.arange(obs.shape[1]), dead)
    on_live[:, live] = mixed[:, live]
    print(
        f"\nStandard normalization, {args.epochs} epochs: mean |action change| on {len(obs)} "
        f"held-out states under mix noise {level:g} on the {len(dead)} dead dims only or the "
        f"{len(live)} live dims only (actions lie in [-1, 1]):\n"
    )
    print("| method | dead dims only | live dims only |")
    print("|---|---|---|")
    for method in args.sensitivity_methods:
        policy = make_policy(Cell(args.task, method, "standard", seed=0), space, env.action_space)
        policy.learn_from_demos(train, n_epochs=args.epochs, val_demos=val)
        clean = policy.predict(obs, deterministic=True)[0]
        changes = [
            np.abs(policy.predict(x.astype(np.float32), deterministic=True)[0] - clean).mean()
            for x in (on_dead, on_live)
        ]
        print(f"| {method} | {changes[0]:.3f} | {changes[1]:.3f} |", flush=True)


if __name__ == "__main__":
    main()
