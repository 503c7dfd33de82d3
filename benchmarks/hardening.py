"""Hostile and careless input, measured: checkpoints, fuzzed predict inputs, killed saves, CLI.

    python -m benchmarks.hardening [--quick] [--out benchmarks/results/hardening.md]

Every generated hostile checkpoint must be refused with ``CheckpointError`` (no pickle payload
may run) within a memory and time bound measured in a subprocess against a valid load; every
fuzzed ``predict`` input must give finite actions or a ``ValueError``; every save killed with
SIGKILL must leave a loadable file and no temp file after the next save; every bad CLI
invocation must print one line and exit with 2 or 1. The tests run the same generators.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file

from benchmarks.common import RESULTS
from sb3_decil import BC, CheckpointError, Demos, load_policy
from sb3_decil.checkpoint import (
    CHECKSUM_KEY,
    FORMAT_VERSION,
    METADATA_KEY,
    metadata_checksum,
    read_checkpoint,
    tensor_checksum,
)

MARKER_ENV = "SB3_DECIL_HOSTILE_MARKER"


class _Payload:
    """Unpickling it would create the file named by ``$SB3_DECIL_HOSTILE_MARKER``."""

    def __reduce__(self):
        return (os.system, (f'touch "${MARKER_ENV}"',))


def trained_bc(path: Path) -> Path:
    """A small valid BC checkpoint (4-d observations, 2-d actions, 2 layers of 8) at ``path``."""
    from gymnasium import spaces

    box = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    act = spaces.Box(-1.0, 1.0, (2,), np.float32)
    rng = np.random.default_rng(0)
    demos = Demos.from_arrays(
        rng.normal(size=(32, 4)), rng.uniform(-1, 1, (32, 2)), rng.normal(size=(32, 4))
    )
    policy = BC(box, act, hidden_dim=8, n_layers=2, seed=0)
    policy.learn_from_demos(demos, n_epochs=2)
    policy.save(path)
    return path


def _rewrite(
    valid: Path,
    target: Path,
    tensors: Callable[[dict], dict] | None = None,
    reseal: bool = True,
    **header: Any,
) -> Path:
    """Copy ``valid`` with its header fields replaced (None removes one) and/or its tensors
    transformed; the checksums are recomputed (the metadata's with ``reseal``), so only the
    intended defect remains."""
    data, meta = read_checkpoint(valid)
    for key, value in header.items():
        if value is None:
            meta.pop(key, None)
        else:
            meta[key] = value
    if tensors is not None:
        data = tensors(data)
        meta["tensor_sha256"] = tensor_checksum(data)
    if reseal and meta.get("format_version") == FORMAT_VERSION:
        meta[CHECKSUM_KEY] = metadata_checksum(meta)
    save_file(data, str(target), metadata={METADATA_KEY: json.dumps(meta)})
    return target


def _raw_safetensors(target: Path, header: dict[str, Any], data: bytes) -> Path:
    text = json.dumps(header).encode()
    target.write_bytes(struct.pack("<Q", len(text)) + text + data)
    return target


def hostile_checkpoints(valid: Path, folder: Path) -> dict[str, Path]:
    """Name -> file: each a checkpoint that must be refused with ``CheckpointError``."""
    folder.mkdir(parents=True, exist_ok=True)
    f = folder.joinpath
    meta = read_checkpoint(valid)[1]
    space = meta["observation_space"]
    files = {}
    with open(f("pickle_payload.safetensors"), "wb") as handle:
        pickle.dump(_Payload(), handle)
    files["pickle payload"] = f("pickle_payload.safetensors")
    torch.save({"weights": _Payload()}, f("torch_pickle.pt"))
    files["torch.save pickle"] = f("torch_pickle.pt")
    files["random bytes"] = f("random.safetensors")
    f("random.safetensors").write_bytes(np.random.default_rng(0).bytes(4096))
    files["truncated"] = f("truncated.safetensors")
    f("truncated.safetensors").write_bytes(valid.read_bytes()[:-100])
    files["lying header offsets"] = _raw_safetensors(
        f("lying.safetensors"),
        {"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 1 << 40]}, "__metadata__": {METADATA_KEY: json.dumps(meta)}},
        b"\0" * 16,
    )  # fmt: skip
    files["huge declared tensor"] = _raw_safetensors(
        f("huge.safetensors"),
        {"w": {"dtype": "F32", "shape": [1 << 40], "data_offsets": [0, 1 << 42]}, "__metadata__": {METADATA_KEY: json.dumps(meta)}},
        b"\0" * 16,
    )  # fmt: skip
    many = {f"t{i}": {"dtype": "F32", "shape": [0], "data_offsets": [0, 0]} for i in range(5000)}
    files["5000 tensor entries"] = _raw_safetensors(
        f("many.safetensors"), {**many, "__metadata__": {METADATA_KEY: json.dumps(meta)}}, b""
    )
    kwargs = meta["kwargs"]
    files["hidden_dim 12000"] = _rewrite(
        valid, f("wide.safetensors"), kwargs={**kwargs, "hidden_dim": 12000}
    )
    files["n_layers 1e6"] = _rewrite(
        valid, f("deep.safetensors"), kwargs={**kwargs, "n_layers": 10**6}
    )
    files["unknown kwarg"] = _rewrite(
        valid, f("kwarg.safetensors"), kwargs={**kwargs, "payload": "x"}
    )
    files["NaN hyperparameter"] = _rewrite(
        valid, f("nan_kwarg.safetensors"), kwargs={**kwargs, "learning_rate": float("nan")}
    )
    diffusion_kwargs = {"hidden_dim": 8, "n_layers": 2}
    for name, extra in (
        ("n_diffusion_steps 1e8", {"n_diffusion_steps": 10**8}),
        ("n_inference_steps 1e7", {"n_inference_steps": 10**7}),
    ):
        files[f"DiffusionPolicy {name}"] = _rewrite(
            valid,
            f(f"diffusion_{len(files)}.safetensors"),
            **{"class": "sb3_decil.DiffusionPolicy"},
            kwargs={**diffusion_kwargs, **extra},
        )
    files["int64 tensors"] = _rewrite(
        valid,
        f("int64.safetensors"),
        tensors=lambda t: {k: v.to(torch.int64) for k, v in t.items()},
    )
    files["NaN weights"] = _rewrite(
        valid,
        f("nan.safetensors"),
        tensors=lambda t: {
            k: v.fill_(float("nan")) if v.is_floating_point() else v for k, v in t.items()
        },
    )
    files["zero normalizer scale"] = _rewrite(
        valid,
        f("scale0.safetensors"),
        tensors=lambda t: {
            **t,
            "obs_normalizer.scale": torch.zeros_like(t["obs_normalizer.scale"]),
        },
    )
    files["infinite normalizer mean"] = _rewrite(
        valid,
        f("meaninf.safetensors"),
        tensors=lambda t: {
            **t,
            "obs_normalizer.mean": torch.full_like(t["obs_normalizer.mean"], float("inf")),
        },
    )
    flipped = bytearray(valid.read_bytes())
    flipped[-7] ^= 0x10  # inside the last tensor's bytes
    f("bitflip.safetensors").write_bytes(bytes(flipped))
    files["bit flip in a weight"] = f("bitflip.safetensors")
    for name, value in (
        ("list", ["BC"]),
        ("int", 3),
        ("missing", None),
        ("unknown", "GAIL"),
        ("long", "X" * 100_000),
    ):
        files[f"class {name}"] = _rewrite(valid, f(f"class_{name}.safetensors"), **{"class": value})
    for name, value in (
        ("string", "Box"),
        ("list", [1, 2]),
        ("int", 4),
        ("int64 inf bounds", {**space, "dtype": "int64"}),
        ("huge shape", {**space, "shape": [10**9]}),
        ("low > high", {**space, "low": [1.0] * 4, "high": [0.0] * 4}),
    ):
        files[f"observation_space {name}"] = _rewrite(
            valid, f(f"space_{len(files)}.safetensors"), observation_space=value
        )
    files["observation_space null"] = _rewrite(
        valid, f("space_null.safetensors"), observation_space=None
    )
    files["kwargs a list"] = _rewrite(valid, f("kwargs_list.safetensors"), kwargs=[1, 2])
    env_ids = (("int", 5), ("empty", ""), ("long", "X" * 100_000), ("module", "evilmod:Foo-v0"))
    for name, value in env_ids:
        files[f"env_id {name}"] = _rewrite(valid, f(f"env_id_{name}.safetensors"), env_id=value)
    # integrity: a checksum deleted, metadata changed after sealing, the older format claimed
    files["metadata checksum deleted"] = _rewrite(
        valid, f("no_checksum.safetensors"), reseal=False, **{CHECKSUM_KEY: None}
    )
    files["tensor checksum deleted"] = _rewrite(
        valid, f("no_tensor_checksum.safetensors"), tensor_sha256=None
    )
    files["bounds changed after sealing"] = _rewrite(
        valid,
        f("unsealed_bounds.safetensors"),
        reseal=False,
        action_space={**meta["action_space"], "high": [1e30] * len(meta["action_space"]["high"])},
    )
    files["format 1 claimed with a metadata checksum"] = _rewrite(
        valid, f("downgraded.safetensors"), format_version=1
    )
    for name, value in (("true", True), ("1.0", 1.0), ('"1"', "1"), ("999", 999)):
        files[f"format_version {name}"] = _rewrite(
            valid, f(f"version_{len(files)}.safetensors"), format_version=value
        )
    files["wrong tensor shapes"] = _rewrite(
        valid,
        f("shapes.safetensors"),
        tensors=lambda t: {
            k: torch.zeros(3, 3) if k.endswith("weight") else v for k, v in t.items()
        },
    )
    files["missing tensor"] = _rewrite(
        valid, f("missing.safetensors"), tensors=lambda t: dict(list(t.items())[1:])
    )
    return files  # fmt: skip


_LOADER = """
import json, os, resource, sys, time
os.environ["{marker}"] = sys.argv[1]
from sb3_decil import CheckpointError, load_policy
def rss(): return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
start = time.perf_counter(); load_policy(sys.argv[2], device="cpu"); valid_s = time.perf_counter() - start
base = rss(); results = {{}}
for name, path in json.loads(sys.argv[3]).items():
    start = time.perf_counter()
    try:
        load_policy(path, device="cpu"); outcome = "loaded"
    except CheckpointError as error:
        outcome = "CheckpointError"
    except BaseException as error:
        outcome = type(error).__name__ + ": " + str(error)[:200]
    results[name] = {{"outcome": outcome, "seconds": time.perf_counter() - start, "rss_mb": rss() - base}}
print(json.dumps({{"valid_seconds": valid_s, "results": results}}))
"""


def load_in_subprocess(valid: Path, files: dict[str, Path], marker: Path) -> dict[str, Any]:
    """Load ``valid`` then each file in one fresh process; per file the outcome, seconds and
    the growth of peak RSS (MB) over the valid load."""
    script = _LOADER.format(marker=MARKER_ENV)
    done = subprocess.run(
        [sys.executable, "-c", script, str(marker), str(valid), json.dumps({k: str(v) for k, v in files.items()})],
        capture_output=True, text=True, timeout=600, check=True,
    )  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def fuzz_predict(policy: Any, n: int, seed: int = 0) -> dict[str, int]:
    """Random predict inputs (shapes, dtypes, magnitudes, NaN/inf, objects): counts of finite
    answers, ValueErrors and anything else (which must be 0)."""
    rng = np.random.default_rng(seed)
    counts = {"finite actions": 0, "ValueError": 0, "other": 0}
    dim = policy.obs_dim
    for _ in range(n):
        kind = rng.integers(6)
        shape = [(dim,), (int(rng.integers(1, 5)), dim), (dim + 1,), (2, 2, dim), ()][
            rng.integers(5)
        ]
        if kind == 0:
            x = rng.normal(size=shape) * 10.0 ** rng.integers(-3, 45)
        elif kind == 1:
            x = rng.normal(size=shape).astype(
                rng.choice(["float16", "float32", "float64", "int64", "int8", "bool"])
            )
        elif kind == 2:
            x = rng.normal(size=shape)
            if x.size:
                x.flat[rng.integers(x.size)] = rng.choice([np.nan, np.inf, -np.inf])
        elif kind == 3:
            x = np.array(["a"] * int(np.prod(shape))).reshape(shape)
        elif kind == 4:
            x = [[1.0, "b"]] if rng.random() < 0.5 else [[1.0], [1.0, 2.0]]
        else:
            x = rng.normal(size=shape).tolist()
        try:
            actions, _ = policy.predict(x)
        except ValueError:
            counts["ValueError"] += 1
            continue
        except Exception:  # noqa: BLE001 - counted, must stay 0
            counts["other"] += 1
            continue
        counts["finite actions" if np.all(np.isfinite(actions)) else "other"] += 1
    return counts


_SAVER = """
import sys, torch
from sb3_decil import BC, load_policy
policy = load_policy(sys.argv[1], device="cpu")
print("ready", flush=True)
while True:
    policy.save(sys.argv[2])
"""


def kill_during_save(valid: Path, folder: Path, n: int, seed: int = 0) -> dict[str, int]:
    """Kill a process that saves in a loop ``n`` times with SIGKILL at random moments; after
    each kill the target must load, and the next save must leave no temp file behind."""
    rng = np.random.default_rng(seed)
    target = folder / "target.safetensors"
    target.write_bytes(valid.read_bytes())
    counts = {"kills": 0, "loadable after kill": 0, "clean after next save": 0}
    for _ in range(n):
        process = subprocess.Popen([sys.executable, "-c", _SAVER, str(valid), str(target)], stdout=subprocess.PIPE, text=True)  # fmt: skip
        process.stdout.readline()
        time.sleep(float(rng.uniform(0.0, 0.05)))
        process.send_signal(signal.SIGKILL)
        process.wait()
        counts["kills"] += 1
        try:
            policy = load_policy(target, device="cpu")
            counts["loadable after kill"] += 1
        except CheckpointError:
            continue
        policy.save(target)
        if not list(folder.glob(".target.safetensors.*.tmp")):
            counts["clean after next save"] += 1
    return counts


def cli_files(folder: Path) -> dict[str, str]:
    """A demos file and a tiny BC checkpoint made with the CLI itself."""
    from sb3_decil.cli import main as cli

    folder.mkdir(parents=True, exist_ok=True)
    demos, policy = folder / "demos.npz", folder / "bc.safetensors"
    assert cli(["collect", str(demos), "--n-episodes", "2"]) == 0
    train = ["train", str(demos), "--method", "BC", "--out", str(policy), "--n-epochs", "2"]
    assert cli([*train, "--no-progress", "--kwargs", "hidden_dim=8", "n_layers=1"]) == 0
    other = folder / "other_demos.npz"  # 3-dim observations, 1-dim actions: not Intersection's
    rows = np.zeros((4, 3), np.float32)
    Demos(rows, rows[:, :1], rows, np.zeros(4, np.int64)).save(other)
    return {"demos": str(demos), "policy": str(policy), "dir": str(folder), "other": str(other)}


def cli_cases(files: dict[str, str]) -> dict[str, tuple[list[str], int, str]]:
    """Name -> (argv, expected exit status, text the one-line message must contain)."""
    d, p = files["demos"], files["policy"]
    out = str(Path(files["dir"]) / "out.safetensors")
    train = ["train", d, "--out", out, "--n-epochs", "1", "--no-progress"]
    return {
        "unknown env": (["eval", p, "--env", "NoSuchEnv-v0"], 2, "NoSuchEnv"),
        "unknown kwarg": ([*train, "--method", "BC", "--kwargs", "bogus=1"], 2, "unknown hyperparameter"),
        "kwarg of wrong type": ([*train, "--method", "BC", "--kwargs", "hidden_dim=abc"], 2, "hidden_dim must be int"),
        "negative size": ([*train, "--method", "BC", "--kwargs", "hidden_dim=-4"], 2, "hidden_dim must be in"),
        "seed in kwargs": ([*train, "--method", "BC", "--kwargs", "seed=3"], 2, "--seed"),
        "NaN noise": ([*train, "--method", "DeCIL", "--kwargs", "noise_std=NaN"], 2, "noise_std must be finite"),
        "kwarg without =": ([*train, "--method", "BC", "--kwargs", "hidden_dim"], 2, "expected key=value"),
        "unknown method": ([*train, "--method", "ppo"], 2, "unknown method 'ppo'"),
        "zero epochs": (["train", d, "--out", out, "--n-epochs", "0"], 2, "must be an integer >= 1"),
        "zero batch": (["train", d, "--out", out, "--batch-size", "0"], 2, "must be an integer >= 1"),
        "zero gradient steps": (["train", d, "--out", out, "--gradient-steps", "0"], 2, "must be an integer >= 1"),
        "epochs and gradient steps": ([*train, "--gradient-steps", "5"], 2, "not allowed with argument"),
        "zero episodes": (["eval", p, "--episodes", "0"], 2, "must be an integer >= 1"),
        "negative episodes": (["eval", p, "--episodes", "-3"], 2, "must be an integer >= 1"),
        "bogus device": (["eval", p, "--device", "bogus"], 2, "unknown device 'bogus'"),
        "negative noise": (["eval", p, "--noise-levels", "-1"], 2, "finite number >= 0"),
        "nan noise": (["eval", p, "--noise-levels", "nan"], 2, "finite number >= 0"),
        "mix level above 1, last": (["eval", p, "--noise-levels", "0", "0.5", "2"], 2, "must be in [0, 1] for mode 'mix'"),
        "bad env kwargs": (["eval", p, "--env-kwargs", "human=robot"], 2, "human"),
        "discrete env": (["eval", p, "--env", "CartPole-v1"], 2, "does not match"),
        "StableBC without controlled_dims": ([*train, "--method", "StableBC", "--env", "Pendulum-v1"], 2, ""),
        "zero threads": (["demo", "--threads", "0"], 2, "must be an integer >= 1"),
        "missing demos": (["train", str(Path(files["dir"]) / "none.npz"), "--out", out], 2, "could not read demos"),
        "not a checkpoint": (["eval", d], 2, "not a readable sb3_decil checkpoint"),
        "no expert for env": (["collect", out, "--env", "Pendulum-v1"], 2, "no scripted expert"),
        "unknown subcommand": (["fly"], 2, "invalid choice"),
        "inference of a BC checkpoint": (["eval", p, "--inference", "filter"], 2, "--inference applies to DeCIL"),
        "unknown inference": (["eval", p, "--inference", "kalman"], 2, "invalid choice: 'kalman'"),
        "noise scale without gaussian": (["eval", p, "--noise-scale", d], 2, "add --noise-mode gaussian"),
        "noise scale of other spaces": (["eval", p, "--noise-mode", "gaussian", "--noise-scale", files["other"]], 2, "have shape (3,)"),
        "missing noise scale": (["eval", p, "--noise-mode", "gaussian", "--noise-scale", str(Path(files["dir"]) / "none.npz")], 2, "could not read demos"),
        "unknown noise side": (["eval", p, "--noise-on", "wheels"], 2, "invalid choice: 'wheels'"),
        "noise levels without a value": (["eval", p, "--noise-levels"], 2, "expected at least one argument"),
        "demos of another env": ([*train, "--env", "Pendulum-v1"], 2, "--env Pendulum-v1 does not fit"),
        "unwritable out": ([*train, "--method", "BC", "--kwargs", "hidden_dim=8", "--out", "/proc/no/x.safetensors"], 1, "cannot save"),
    }  # fmt: skip


def run_cli_case(argv: list[str]) -> tuple[int, str]:
    """(exit status, stderr) of one in-process CLI run."""
    import contextlib
    import io

    from sb3_decil.cli import main as cli

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            status = cli(argv)
        except SystemExit as exit_:  # argparse's own errors
            status = exit_.code
    return status, err.getvalue().strip()


def check_cli_case(argv: list[str], code: int, match: str) -> str | None:
    """None when the invocation exits with ``code`` printing one line containing ``match`` and
    no traceback, else what went wrong."""
    status, err = run_cli_case(argv)
    if status != code or len(err.splitlines()) != 1 or "Traceback" in err or match not in err:
        return f"exit {status}: {err[-300:]}"
    return None


def run_cli_cases(folder: Path) -> dict[str, int]:
    files = cli_files(folder)
    cases = cli_cases(files)
    failures = [name for name, case in cases.items() if check_cli_case(*case) is not None]
    return {"cases": len(cases), "passed": len(cases) - len(failures)}


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.hardening", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer fuzz inputs and kills")
    parser.add_argument("--out", type=Path, default=RESULTS / "hardening.md")
    parser.add_argument("--work", type=Path, default=Path("/tmp/sb3_decil_hardening"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    args.work.mkdir(parents=True, exist_ok=True)
    valid = trained_bc(args.work / "valid.safetensors")
    files = hostile_checkpoints(valid, args.work / "hostile")
    marker = args.work / "payload_ran"
    marker.unlink(missing_ok=True)
    loads = load_in_subprocess(valid, files, marker)
    fuzz = fuzz_predict(load_policy(valid, device="cpu"), 200 if args.quick else 2000)
    kills = kill_during_save(valid, args.work, 5 if args.quick else 50)
    cli = run_cli_cases(args.work / "cli")
    refused = sum(r["outcome"] == "CheckpointError" for r in loads["results"].values())
    worst_rss = max(r["rss_mb"] for r in loads["results"].values())
    worst_s = max(r["seconds"] for r in loads["results"].values())
    lines = [
        "# Hardening: hostile and careless input",
        "",
        f"Generated by `python -m benchmarks.hardening{' --quick' if args.quick else ''}`.",
        "",
        "| what | tried | survived |",
        "|---|---|---|",
        f"| hostile checkpoint files (refused with CheckpointError) | {len(files)} | {refused} |",
        f"| pickle payload ran | – | {'**yes**' if marker.exists() else 'never'} |",
        f"| fuzzed predict inputs (finite actions or ValueError) | {sum(fuzz.values())} | {fuzz['finite actions'] + fuzz['ValueError']} |",
        f"| saves killed with SIGKILL (loadable after / clean after next save) | {kills['kills']} | {kills['loadable after kill']} / {kills['clean after next save']} |",
        f"| bad CLI invocations (one line, exit 2 or 1, no traceback) | {cli['cases']} | {cli['passed']} |",
        "",
        f"A valid load takes {loads['valid_seconds']:.3f} s in a fresh process; the worst hostile file",
        f"took {worst_s:.3f} s and grew peak RSS by {worst_rss:.1f} MB beyond the valid load",
        "(bound: +2 s, +200 MB).",
        "",
        "| hostile checkpoint | outcome | s | +MB peak RSS |",
        "|---|---|---|---|",
        *(f"| {name} | {r['outcome']} | {r['seconds']:.3f} | {r['rss_mb']:.1f} |" for name, r in loads["results"].items()),
        "",
        f"Fuzzed predict outcomes: {fuzz}.",
        "",
    ]  # fmt: skip
    args.out.write_text("\n".join(lines))
    print("\n".join(lines[:12]))


if __name__ == "__main__":
    main()
