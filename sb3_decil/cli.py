"""Command line: ``sb3-decil [--import MODULE] {demo,collect,train,eval,export}`` (also
``python -m sb3_decil``)."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

import gymnasium as gym
import torch

from sb3_decil.algorithms import DART
from sb3_decil.data import Demos, collect_demos
from sb3_decil.deploy import OnnxPolicy
from sb3_decil.envs import (
    ENVS,
    INTERSECTION_ID,
    METAWORLD_ALIAS_PREFIX,
    IntersectionExpert,
    canonical_env_id,
    make_expert,
    metaworld_env_id,
)
from sb3_decil.errors import SaveError, SpaceMismatchError, UsageError, missing_extra
from sb3_decil.evaluation import EvalResult, evaluate, evaluate_under_noise, format_table
from sb3_decil.files import as_path, check_save_target
from sb3_decil.policies import BC, DeCIL, ImitationPolicy, load_policy, policy_class
from sb3_decil.policies.base import builtin_policy_names
from sb3_decil.policies.decil import INFERENCE_MODES
from sb3_decil.spaces import check_spaces_match
from sb3_decil.training import interrupts_propagate
from sb3_decil.wrappers import NOISE_MODES, SCALED_NOISE_MODES

METAWORLD_PREFIX = METAWORLD_ALIAS_PREFIX
"""Short spelling of the MetaWorld ids (``metaworld/<task>`` is ``sb3_decil/MetaWorld-<task>``;
both are registered gymnasium ids)."""
EVAL_SEED = 10_000
"""Evaluation episodes are seeded from here on, disjoint from the demo seeds 0, 1, ..."""


def _parse_kwargs(pairs: Sequence[str]) -> dict[str, Any]:
    """``["noise_std=0.2", "variant=joint"]`` -> kwargs; values are JSON when they parse."""
    kwargs: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise UsageError(f"expected key=value, got {pair!r}")
        try:
            kwargs[key] = json.loads(value)
        except json.JSONDecodeError:
            kwargs[key] = value
    return kwargs


def _policy_class(name: str) -> type[ImitationPolicy]:
    try:
        return policy_class(name)
    except KeyError:
        raise UsageError(
            f"unknown method {name!r}; choose from {builtin_policy_names()}, or give your own "
            "class's module.Class with --import module"
        ) from None


def import_module(name: str) -> None:
    """Import ``name`` (``--import``, or the module of an ``--env module:Id``) as ``python -m``
    would, the working folder first on the path; UsageError naming it when that fails."""
    if os.getcwd() not in sys.path and "" not in sys.path:  # the console script's path lacks it
        sys.path.insert(0, os.getcwd())
    try:
        importlib.import_module(name)
    except ImportError as error:
        raise UsageError(f"cannot import {name!r}: {error}") from error


def _env_id(name: str) -> str:
    """A registered env id, with ``metaworld/<task>`` read as ``sb3_decil/MetaWorld-<task>``;
    ``module:Id`` (gymnasium's form) imports ``module`` first and names ``Id``."""
    if ":" in name:
        module, _, name = name.partition(":")
        import_module(module)
    return canonical_env_id(name)


def _recorded_env(env_id: str | None, path: Any, default: str) -> tuple[str, str]:
    """(the env to use, where it came from, for messages): the id recorded in the file at
    ``path``, else ``default``. UsageError for a recorded id that is not registered here (an
    id read from a file is never imported from: files refuse ``module:Id`` ids on load)."""
    if env_id is None:
        return default, " (the default)"
    if env_id not in gym.registry:
        raise UsageError(
            f"{path} records the env {env_id!r}, which is not registered here (--import the "
            "module that registers it, or pass --env)"
        )
    return env_id, f" (recorded in {path})"


def results_table(results: dict[str, dict[str, EvalResult]]) -> str:
    """Markdown table: one row per method, one column per case, mean ± SEM."""
    cases = list(next(iter(results.values())))
    lines = ["| method | " + " | ".join(cases) + " |", "|---" * (len(cases) + 1) + "|"]
    for method, row in results.items():
        lines.append(
            f"| {method} | "
            + " | ".join(f"{row[c].mean:.2f} ± {row[c].sem:.2f}" for c in cases)
            + " |"
        )
    return "\n".join(lines)


def plot_results(results: dict[str, dict[str, EvalResult]], path: Path) -> bool:
    """Bar chart of mean return ± SEM per method and case; False if matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(missing_extra("matplotlib", "bench", "matplotlib>=3.5") + ": no plot written")
        return False
    methods = list(results)
    cases = list(results[methods[0]])
    figure, axis = plt.subplots(figsize=(6, 3.5))
    width = 0.8 / len(methods)
    for i, method in enumerate(methods):
        xs = [c + (i - (len(methods) - 1) / 2) * width for c in range(len(cases))]
        means = [results[method][case].mean for case in cases]
        sems = [results[method][case].sem for case in cases]
        axis.bar(xs, means, width, yerr=sems, capsize=3, label=method)
    axis.set_xticks(range(len(cases)), cases)
    axis.set_ylabel("return (= -cost), mean ± SEM")
    axis.set_title("Intersection")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return True


def _evaluate_cases(policy: Any, env_id: str, episodes: int, seed: int) -> dict[str, EvalResult]:
    """One evaluation per case that ``env_id``'s registration declares
    (:attr:`sb3_decil.envs.EnvEntry.evaluation_cases`)."""
    return {
        case: evaluate(policy, env_id, episodes, seed=seed, env_kwargs=dict(kw))
        for case, kw in ENVS[env_id].evaluation_cases.items()
    }


def cmd_demo(args: argparse.Namespace) -> None:
    start = time.perf_counter()
    torch.set_num_threads(args.threads)
    out = as_path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = gym.make(INTERSECTION_ID)
    demos = Demos.collect(env, IntersectionExpert(), n_episodes=args.n_demos, seed=args.seed)
    demos.save(out / "demos.npz")
    print(f"collected {demos}")
    results = {
        "expert": _evaluate_cases(IntersectionExpert(), INTERSECTION_ID, args.episodes, EVAL_SEED)
    }
    for name, cls in (("BC", BC), ("DeCIL", DeCIL)):
        policy = cls(env.observation_space, env.action_space, seed=args.seed)
        policy.learn_from_demos(demos, n_epochs=args.n_epochs, progress_bar=not args.no_progress)
        policy.save(out / f"{name.lower()}.safetensors")
        results[name] = _evaluate_cases(policy, INTERSECTION_ID, args.episodes, EVAL_SEED)
    table = results_table(results)
    elapsed = time.perf_counter() - start
    summary = (
        f"Intersection, {args.n_demos} demos, {args.episodes} evaluation episodes per cell "
        f"(return = -cost, higher is better; ± is the SEM over episodes)\n\n{table}\n\n"
        f"wall time: {elapsed:.0f} s\n"
    )
    (out / "results.md").write_text(summary)
    rows = ["method,case,mean_return,sem_return,n_episodes"] + [
        f"{method},{case},{r.mean:.4f},{r.sem:.4f},{len(r.returns)}"
        for method, cases in results.items()
        for case, r in cases.items()
    ]
    (out / "results.csv").write_text("\n".join(rows) + "\n")
    plotted = plot_results(results, out / "results.png")
    print("\n" + summary)
    print(
        f"wrote {out}/: demos.npz, bc.safetensors, decil.safetensors, results.md, results.csv"
        + (", results.png" if plotted else "")
    )


def _expert_env_names() -> list[str]:
    """The registered envs with a scripted expert, for messages (MetaWorld's as one)."""
    names = sorted(e for e in ENVS if not e.startswith(metaworld_env_id("")))
    return [*names, f"{METAWORLD_PREFIX}<task> (MetaWorld MT50 tasks)"]


def cmd_collect(args: argparse.Namespace) -> None:
    _check_out(args.out)  # before the episodes, not after them
    env_id = _env_id(args.env)
    env_kwargs = _parse_kwargs(args.env_kwargs)
    if env_id not in ENVS:
        raise UsageError(
            f"no scripted expert for {args.env!r}; collect supports "
            f"{', '.join(_expert_env_names())}, and an env of yours whose register_env call "
            "names an expert (sb3-decil --import your_module)"
        )
    if env_id == INTERSECTION_ID:  # one env, episode i reset with seed + i (as Demos.collect)
        env = gym.make(env_id, **env_kwargs)
        demos = Demos.collect(env, make_expert(env_id), n_episodes=args.n_episodes, seed=args.seed)
    else:
        demos = collect_demos(
            lambda seed: gym.make(env_id, **env_kwargs),
            make_expert(env_id),
            args.n_episodes,
            args.seed,
            only_successful=ENVS[env_id].successful_demos_only,
        )
    demos.save(args.out)
    print(f"wrote {demos} to {args.out}")


@contextlib.contextmanager
def _naming_env_kwargs(pairs: Sequence[str]) -> Iterator[None]:
    """Re-raise a TypeError or ValueError from inside the env's episodes as a UsageError that
    names ``--env-kwargs``, when any were given (a value of the wrong type fails only there)."""
    try:
        yield
    except (TypeError, ValueError) as error:
        if not pairs or isinstance(error, UsageError):
            raise
        raise UsageError(
            f"{error} (the env ran with --env-kwargs {' '.join(pairs)}: check their values)"
        ) from error


@contextlib.contextmanager
def _naming_env(env: str, source: str = "") -> Iterator[None]:
    """Re-raise a SpaceMismatchError naming the env it was checked against (and ``source``,
    where that env came from) first: the one-line error cuts long space reprs."""
    try:
        yield
    except SpaceMismatchError as error:
        raise SpaceMismatchError(
            f"--env {env}{source} does not fit (pass the env the policy or demos are for): {error}"
        ) from error


def _check_out(path: str) -> None:
    """UsageError, before any work, for an output path that no save can write."""
    try:
        check_save_target(path)
    except SaveError as error:
        raise UsageError(str(error)) from None


def cmd_train(args: argparse.Namespace) -> None:
    _check_out(args.out)  # before the training, not after it
    demos = Demos.load(args.demos)
    env_name, source = args.env, ""
    if env_name is None:
        env_name, source = _recorded_env(demos.env_id, args.demos, INTERSECTION_ID)
    env = gym.make(_env_id(env_name), **_parse_kwargs(args.env_kwargs))
    with _naming_env(env_name, source):
        demos.check_spaces(env.observation_space, env.action_space)
    cls = _policy_class(args.method)
    kwargs = _parse_kwargs(args.kwargs)
    if "seed" in kwargs or "device" in kwargs:
        raise UsageError("give the seed with --seed (and no device in --kwargs), not in --kwargs")
    policy = cls(env.observation_space, env.action_space, seed=args.seed, **kwargs)
    val_demos = None
    if args.val_episodes:
        demos, val_demos = demos.split(val_episodes=args.val_episodes)
    log = policy.learn_from_demos(
        demos,
        n_epochs=args.n_epochs,
        batch_size=args.batch_size,
        val_demos=val_demos,
        progress_bar=not args.no_progress,
        gradient_steps=args.gradient_steps,
    )
    if isinstance(policy, DART) and args.dart_iterations:
        _run_dart(policy, env_name, args)
    policy.env_id = _env_id(env_name)
    policy.save(args.out)
    last = {k: round(v, 6) for k, v in log[-1].items()} if log else {}
    print(f"trained {cls.__name__} on {demos}; last epoch: {last}; saved to {args.out}")


def _run_dart(policy: DART, env_name: str, args: argparse.Namespace) -> None:
    """DART's iterations after its initial demos: the env's scripted expert is queried."""
    env_id = _env_id(env_name)
    if env_id not in ENVS:
        raise UsageError(
            f"DART queries an expert, and {env_name!r} ships none; use an env with one "
            f"({', '.join(_expert_env_names())}), or --dart-iterations 0 (the learner on the "
            "demos only)"
        )
    history = policy.learn_from_expert(
        _env_factory(env_name, _parse_kwargs(args.env_kwargs)),
        make_expert(env_id),
        n_iterations=args.dart_iterations,
        episodes_per_iteration=args.dart_episodes,
        seed=args.seed,
        n_epochs=args.n_epochs,
        batch_size=args.batch_size,
        progress_bar=not args.no_progress,
        gradient_steps=args.gradient_steps,
    )
    for entry in history:
        print(
            f"DART iteration {entry['iteration']}: tr Sigma {entry['noise_trace']:.4g}, "
            f"{entry['transitions']} labelled transitions, noisy expert return "
            f"{entry['expert_return']:.2f}"
        )


def _env_factory(name: str, env_kwargs: dict[str, Any]) -> Callable[[int], gym.Env]:
    """``make_env(seed)`` for a Gymnasium id (``metaworld/<task>`` included); MetaWorld envs
    take the seed at construction, since MetaWorld ignores reset seeds."""
    env_id = _env_id(name)
    if env_id.startswith(metaworld_env_id("")):
        return lambda seed: gym.make(env_id, seed=seed, **env_kwargs)
    return lambda seed: gym.make(env_id, **env_kwargs)


NOISE_SIDES = {
    "both": "observations and actions",
    "observations": "observations",
    "actions": "actions",
}
"""``eval --noise-on`` choices and what each perturbs."""


def _noise_scales(path: Path, policy: Any) -> tuple[Any, Any]:
    """Each observed dim's and each action dim's std over the demos at ``path`` (``eval
    --noise-scale``), checked against the policy's spaces."""
    demos = Demos.load(path)
    obs_std, act_std = demos.states().std(axis=0), demos.actions.std(axis=0)
    for name, std, space in (
        ("observation", obs_std, policy.observation_space),
        ("action", act_std, policy.action_space),
    ):
        if std.shape != space.shape:
            raise UsageError(
                f"--noise-scale {path}: its {name}s have shape {std.shape}, the policy's "
                f"{name} space {space.shape}"
            )
    return obs_std, act_std


def _describe(policy: ImitationPolicy | OnnxPolicy) -> str:
    """ "DeCIL, inference=adaptive_filter", "BC", "OnnxPolicy (DeCIL, inference=filter)"."""
    if isinstance(policy, OnnxPolicy):
        mode = f", inference={policy.info.inference}" if policy.info.inference else ""
        return f"OnnxPolicy ({policy.info.policy_class}{mode})"
    inference = f", inference={policy.inference}" if isinstance(policy, DeCIL) else ""
    return f"{type(policy).__name__}{inference}"


def _eval_env(
    args: argparse.Namespace, policy: ImitationPolicy | OnnxPolicy
) -> tuple[str, Callable[[int], gym.Env]]:
    """The env ``eval`` runs on (``--env``, else the one recorded in the checkpoint, else
    Intersection) and its ``make_env(seed)``, checked against the policy's spaces before any
    episode runs."""
    env_name, source = args.env, ""
    if env_name is None:
        env_name, source = _recorded_env(policy.env_id, args.policy, INTERSECTION_ID)
    make_env = _env_factory(env_name, _parse_kwargs(args.env_kwargs))
    probe = make_env(args.seed)
    try:
        with _naming_env(env_name, source):
            check_spaces_match(
                policy.observation_space,
                policy.action_space,
                probe.observation_space,
                probe.action_space,
            )
    finally:
        probe.close()
    return env_name, make_env


def cmd_export(args: argparse.Namespace) -> None:
    out = as_path(args.out) if args.out is not None else as_path(args.policy).with_suffix(".onnx")
    if out.resolve() == as_path(args.policy).resolve():
        raise UsageError(f"--out {out} is the checkpoint itself: name another file")
    policy = load_policy(args.policy, device="cpu")
    if args.inference is not None:
        _require_decil(policy, args.policy).set_inference(args.inference)
    policy.export_onnx(out)
    print(f"wrote {out} ({_describe(policy)}): run it with sb3_decil.deploy.OnnxPolicy")


def _require_decil(policy: ImitationPolicy | OnnxPolicy, path: str) -> DeCIL:
    """``policy``, for ``--inference``; UsageError unless it is a DeCIL."""
    if not isinstance(policy, DeCIL):
        raise UsageError(f"--inference applies to DeCIL; {path} holds {type(policy).__name__}")
    return policy


def cmd_eval(args: argparse.Namespace) -> None:
    if args.noise_scale is not None and args.noise_mode not in SCALED_NOISE_MODES:
        raise UsageError(
            "--noise-scale scales modes gaussian, ou and outliers: add --noise-mode gaussian"
        )
    policy: ImitationPolicy | OnnxPolicy
    if Path(args.policy).suffix.lower() == ".onnx":
        if args.inference is not None:
            raise UsageError(
                f"--inference applies to checkpoints; {args.policy} is an ONNX export, which runs "
                "in the mode it was exported in (sb3-decil export --inference MODE)"
            )
        policy = OnnxPolicy(args.policy)
    else:
        policy = load_policy(args.policy, device=args.device)
    env_name, make_env = _eval_env(args, policy)
    modes: list[str | None] = [None]  # None: the policy as loaded
    if args.inference is not None:
        _require_decil(policy, args.policy)
        modes = list(dict.fromkeys(args.inference))
    obs_std = act_std = None
    if args.noise_scale is not None:
        obs_std, act_std = _noise_scales(args.noise_scale, policy)
    levels = args.noise_levels or [0.0]
    scale = " x each dim's demo std" if args.noise_scale is not None else ""
    noise_on = args.noise_on
    if isinstance(policy.action_space, gym.spaces.Discrete) and noise_on != "observations":
        if noise_on == "actions":
            raise UsageError(
                f"{args.policy} acts in {policy.action_space}, whose actions take no noise: "
                "use --noise-on observations"
            )
        noise_on = "observations"  # the default "both": noise on what can take it
    obs_mode = args.noise_mode if noise_on != "actions" else None
    act_mode = args.noise_mode if noise_on != "observations" else None
    for index, mode in enumerate(modes):
        if mode is not None:
            assert isinstance(policy, DeCIL)  # modes come from --inference: checked above
            policy.set_inference(mode)
        with _naming_env_kwargs(args.env_kwargs):
            rows = evaluate_under_noise(
                policy,
                make_env,
                levels,
                n_episodes=args.episodes,
                seed=args.seed,
                obs_mode=obs_mode,
                act_mode=act_mode,
                obs_std=None if obs_mode is None else obs_std,
                act_std=None if act_mode is None else act_std,
                progress_bar=len(levels) > 1 and not args.no_progress,
            )
        noise = (
            "clean"
            if levels == [0.0]
            else f"{args.noise_mode} noise{scale} on {NOISE_SIDES[noise_on]}"
        )
        print(("\n" if index else "") + f"{_describe(policy)} on {env_name} ({noise})")
        print(format_table(rows))


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit status 2), for the parser and its subcommands."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def _nonnegative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text}")
    return value


def _noise_level(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def _device(text: str) -> str:
    if text != "auto":
        try:
            torch.device(text)
        except RuntimeError:
            raise argparse.ArgumentTypeError(
                f"unknown device {text!r}; use auto, cpu, cuda or cuda:N"
            ) from None
    return text


for _type, _name in ((_positive_int, "positive integer"), (_nonnegative_int, "integer >= 0"),
                     (_noise_level, "noise level"), (_device, "device")):  # fmt: skip
    _type.__name__ = _name  # argparse names the type in its "invalid ... value" message


def build_parser() -> argparse.ArgumentParser:
    """The ``sb3-decil`` argument parser (subcommands demo, collect, train, eval and export)."""
    parser = _Parser(
        prog="sb3-decil",
        description="Collect expert demos, train a policy on them, evaluate it under noise, "
        "export it to ONNX (also: python -m sb3_decil).",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.add_argument(
        "--import",
        dest="imports",
        action="append",
        default=[],
        metavar="MODULE",
        help="import this module first (repeatable): your policy classes for --method and for "
        "the checkpoints they saved, your register_env calls for --env",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser(
        "demo", help="collect Intersection demos, train BC and DeCIL, evaluate, plot"
    )
    demo.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    demo.add_argument("--n-demos", type=_positive_int, default=10)
    demo.add_argument(
        "--episodes", type=_positive_int, default=100, help="evaluation episodes per case"
    )
    demo.add_argument(
        "--n-epochs", type=_positive_int, default=None, help="default: 6000 gradient steps"
    )
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--no-progress", action="store_true")
    demo.add_argument(
        "--threads",
        type=_positive_int,
        default=1,
        help="torch CPU threads (default 1: as fast for these small networks, and a busy "
        "machine cannot slow OpenMP's spinning threads down)",
    )
    demo.set_defaults(func=cmd_demo)

    collect = sub.add_parser("collect", help="collect expert demos into an .npz file")
    collect.add_argument("out", help="the .npz file to write")
    collect.add_argument("--env", default=INTERSECTION_ID, help=f"default: {INTERSECTION_ID}")
    collect.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE")
    collect.add_argument("--n-episodes", type=_positive_int, default=10, help="default: 10")
    collect.add_argument(
        "--seed",
        type=int,
        default=0,
        help="base seed: Intersection episode i is reset with seed + i, other envs' attempt k "
        "with derived_seed(seed, k); the same seed gives the same demos",
    )
    collect.set_defaults(func=cmd_collect)

    train = sub.add_parser("train", help="train a policy on a demos file and save it")
    train.add_argument("demos", help=".npz written by `collect` or Demos.save")
    train.add_argument(
        "--method", default="DeCIL", help=f"one of {builtin_policy_names()} (default: DeCIL)"
    )
    train.add_argument("--out", required=True, help="checkpoint path (.safetensors)")
    train.add_argument(
        "--env",
        default=None,
        help="the env to train for (it gives the spaces; the checkpoint records it); default: "
        f"the env the demos were collected on, else {INTERSECTION_ID}",
    )
    train.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE")
    train.add_argument(
        "--kwargs", nargs="*", default=[], metavar="KEY=VALUE", help="policy arguments"
    )
    budget = train.add_mutually_exclusive_group()
    budget.add_argument(
        "--n-epochs", type=_positive_int, default=None, help="default: 6000 gradient steps"
    )
    budget.add_argument(
        "--gradient-steps",
        type=_positive_int,
        default=None,
        help="the budget in gradient steps instead of --n-epochs",
    )
    train.add_argument("--batch-size", type=_positive_int, default=1024)
    train.add_argument("--val-episodes", type=_nonnegative_int, default=0)
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--dart-iterations",
        type=_nonnegative_int,
        default=4,
        help="DART only: noise-injection rounds with the env's expert after the demos "
        "(default 4; 0: the learner, BC unless --kwargs names another, on the demos alone)",
    )
    train.add_argument(
        "--dart-episodes",
        type=_positive_int,
        default=2,
        help="DART only: expert episodes per round",
    )
    train.add_argument("--no-progress", action="store_true")
    train.set_defaults(func=cmd_train)

    evaluate_cmd = sub.add_parser("eval", help="evaluate a saved policy")
    evaluate_cmd.add_argument(
        "policy", help="checkpoint path (.safetensors), or an ONNX export (.onnx, on OnnxPolicy)"
    )
    evaluate_cmd.add_argument(
        "--env",
        default=None,
        help="a Gymnasium id, or metaworld/<task> (e.g. metaworld/drawer-close-v3); default: the "
        f"env `train` recorded in the checkpoint, else {INTERSECTION_ID}",
    )
    evaluate_cmd.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE")
    evaluate_cmd.add_argument("--episodes", type=_positive_int, default=100, help="default: 100")
    evaluate_cmd.add_argument(
        "--seed", type=int, default=EVAL_SEED, help=f"default: {EVAL_SEED} (not a demo seed)"
    )
    evaluate_cmd.add_argument("--device", type=_device, default="auto")
    evaluate_cmd.add_argument("--no-progress", action="store_true")
    evaluate_cmd.add_argument(
        "--noise-levels",
        type=_noise_level,
        nargs="+",
        default=None,
        help="e.g. 0 1e-4 1e-3 (default: 0)",
    )
    evaluate_cmd.add_argument(
        "--noise-mode",
        default="mix",
        choices=NOISE_MODES,
        help="mix (the paper's), gaussian, ou (a drifting sensor) or outliers (a spiking one); "
        "default: mix",
    )
    evaluate_cmd.add_argument(
        "--noise-on",
        default="both",
        choices=tuple(NOISE_SIDES),
        help="what the noise perturbs (default: both, as in the paper; observations: sensor "
        "noise only)",
    )
    evaluate_cmd.add_argument(
        "--noise-scale",
        type=Path,
        default=None,
        metavar="DEMOS",
        help="a demos .npz: the levels of gaussian, ou and outliers noise are multiples of each "
        "dim's std over these demos (default: raw units)",
    )
    evaluate_cmd.add_argument(
        "--inference",
        choices=INFERENCE_MODES,
        nargs="+",
        default=None,
        help="DeCIL only: run the checkpoint's networks in this mode, or in each of these modes "
        "on the same episodes (default: its own)",
    )
    evaluate_cmd.set_defaults(func=cmd_eval)

    export = sub.add_parser(
        "export", help="write a saved policy as an ONNX graph (needs the [export] extra)"
    )
    export.add_argument("policy", help="checkpoint path (.safetensors)")
    export.add_argument(
        "--out", type=Path, default=None, help="the .onnx file (default: the checkpoint's name)"
    )
    export.add_argument(
        "--inference",
        choices=INFERENCE_MODES,
        default=None,
        help="DeCIL only: export in this mode (default: the checkpoint's own)",
    )
    export.set_defaults(func=cmd_export)
    return parser


USAGE_ERRORS = (ValueError, TypeError, KeyError, gym.error.Error)
"""Bad input (arguments, files, spaces, hyperparameters), exit status 2; anything else is 1."""


def _one_line(error: BaseException, limit: int = 400) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    if not isinstance(error, USAGE_ERRORS + (OSError, RuntimeError, ImportError)):
        text = f"{type(error).__name__}: {text}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; bad input prints one line and returns 2, a failure at run time returns 1
    (``--debug`` shows the traceback instead), and Ctrl-C stops the command at once and returns
    130: an interrupted ``train`` or ``collect`` writes nothing (a file already at its output
    path is kept), and the files a command wrote before stay (``demo``'s ``demos.npz``)."""
    args = build_parser().parse_args(argv)
    try:
        with interrupts_propagate():  # one Ctrl-C stops every loop, DART's rounds included
            for module in args.imports:
                import_module(module)
            args.func(args)
    except KeyboardInterrupt:
        print("sb3-decil: interrupted (nothing was saved)", file=sys.stderr)
        return 130
    except Exception as error:  # noqa: BLE001 - the CLI's one place that reports every error
        if args.debug:
            raise
        print(f"sb3-decil: error: {_one_line(error)}", file=sys.stderr)
        return 2 if isinstance(error, USAGE_ERRORS) else 1
    return 0
