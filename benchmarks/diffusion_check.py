"""Why DiffusionPolicy fails clean coffee-pull in ``metaworld_noise.py``: training budget or
sampling steps? (one task, one seed, standard normalization, no noise).

Trains ``DiffusionPolicy`` exactly as the benchmark cell does for each epoch budget in
``--epochs``, then evaluates it clean with each DDIM step count in ``--inference-steps``, and
prints a markdown table of return (final-step success).

    python benchmarks/diffusion_check.py [--task coffee-pull-v3] [--epochs 1500 4500]
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch


def main() -> None:
    from metaworld_noise import DATA_DIR, Cell, prepare_cell

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="coffee-pull-v3")
    parser.add_argument("--epochs", type=int, nargs="*", default=[1500, 4500])
    parser.add_argument("--inference-steps", type=int, nargs="*", default=[10, 50])
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)

    from sb3_decil.envs.metaworld import make_metaworld_env
    from sb3_decil.evaluation import evaluate_under_noise

    print(f"{args.task}, seed 0, standard normalization, {args.episodes} clean episodes\n")
    print(
        "| epochs | train s | val loss | "
        + " | ".join(f"{n} DDIM steps" for n in args.inference_steps)
        + " |"
    )
    print("|---|---|---|" + "---|" * len(args.inference_steps))
    for epochs in args.epochs:
        train, val, policy = prepare_cell(
            Cell(args.task, "DiffusionPolicy", "standard", seed=0), quick=False, data_dir=DATA_DIR
        )
        start = time.perf_counter()
        log = policy.learn_from_demos(train, n_epochs=epochs, val_demos=val)
        train_s = time.perf_counter() - start
        cells = []
        for steps in args.inference_steps:
            policy.n_inference_steps = steps
            (row,) = evaluate_under_noise(
                policy,
                lambda seed: make_metaworld_env(args.task, seed=seed),
                [0.0],
                n_episodes=args.episodes,
                seed=100_000,
            )
            cells.append(f"{row.mean_return:.0f} ({row.success_final:.2f})")
        print(
            f"| {epochs} | {train_s:.0f} | {log[-1]['val_loss']:.3f} | " + " | ".join(cells) + " |",
            flush=True,
        )


if __name__ == "__main__":
    main()
