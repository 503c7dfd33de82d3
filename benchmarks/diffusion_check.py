"""Why DiffusionPolicy fails clean coffee-pull in ``metaworld_noise``: training budget or
sampling steps? (one task, seed 0, standard normalization, no noise).

Trains ``DiffusionPolicy`` exactly as the benchmark cell does for each epoch budget in
``--epochs``, then evaluates it clean with each DDIM step count in ``--inference-steps``, and
prints a markdown table of return (final-step success).

    python -m benchmarks.diffusion_check [--task coffee-pull-v3] [--epochs 1500 4500]
    python -m benchmarks.diffusion_check --quick    # 3 demos, 5 epochs, 1 episode (< 1 min)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from benchmarks.common import DATA_DIR, Cell, single_thread
from benchmarks.metaworld_setup import evaluate, make_policy, prepare_cell, train
from benchmarks.report import fmt_return, md_head, md_row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="coffee-pull-v3")
    parser.add_argument("--epochs", type=int, nargs="*", default=[1500, 4500])
    parser.add_argument("--inference-steps", type=int, nargs="*", default=[10, 50])
    parser.add_argument("--data-dir", default=str(DATA_DIR), help="demo cache")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument(
        "--quick", action="store_true", help="3 demos, 5 epochs, 2 and 5 DDIM steps, 1 episode"
    )
    args = parser.parse_args()
    if args.quick:
        args.epochs, args.inference_steps, args.episodes = [5], [2, 5], 1
    single_thread()
    cell = Cell(args.task, "DiffusionPolicy", "standard", seed=0)

    print(f"{args.task}, seed 0, standard normalization, {args.episodes} clean episodes\n")
    steps_columns = (f"{n} DDIM steps" for n in args.inference_steps)
    print("\n".join(md_head("epochs", "train s", "val loss", *steps_columns)))
    for epochs in args.epochs:
        demos, val, policy = prepare_cell(cell, args.quick, Path(args.data_dir))
        log, train_s = train(policy, demos, epochs, val_demos=val)
        returns = []
        for steps in args.inference_steps:  # the trained weights, sampled with `steps` steps
            spaces = policy.observation_space, policy.action_space
            sampler = make_policy(cell, *spaces, n_inference_steps=steps)
            sampler.load_state_dict(policy.state_dict())
            (row,) = evaluate(sampler, cell, [0.0], args.episodes)
            returns.append(fmt_return(row))
        val_loss = f"{log[-1]['val_loss']:.3f}"
        print(md_row(str(epochs), f"{train_s:.0f}", val_loss, *returns), flush=True)


if __name__ == "__main__":
    main()
