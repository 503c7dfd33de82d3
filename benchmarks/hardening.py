"""Hostile and careless input, measured: checkpoints, fuzzed predict inputs, killed saves, CLI.

    python -m benchmarks.hardening [--quick] [--out benchmarks/results/hardening.md]

Every generated hostile checkpoint must be refused with ``CheckpointError`` (no pickle payload
may run) within a memory and time bound measured in a subprocess against a valid load; every
fuzzed ``predict`` input must give finite actions or a ``ValueError``; every save killed with
SIGKILL must leave a loadable file and no temp file after the next save; every bad CLI
invocation must print one line and exit with 2 or 1. Then the probe classes
(:data:`PROBE_CLASSES`: env ids that import code, integrity, deep or huge metadata, demos
archives, special files, resource bounds, Ctrl-C, non-finite outputs, evaluation arguments,
loads during saves), each in a fresh process: every probe must be refused with its named error
or behave correctly, within a time limit, and is measured (seconds, growth of peak RSS). The
tests run the same generators.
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import save_file

from benchmarks.common import RESULTS
from sb3_decil import (
    BC,
    CheckpointError,
    DeCIL,
    Demos,
    DemosError,
    DiffusionPolicy,
    HyperparameterError,
    SpaceMismatchError,
    load_policy,
)
from sb3_decil.algorithms import DART, MOReL
from sb3_decil.checkpoint import (
    CHECKSUM_KEY,
    FORMAT_VERSION,
    METADATA_KEY,
    metadata_checksum,
    read_checkpoint,
    tensor_checksum,
)
from sb3_decil.errors import EnvError, SaveError, TrainingDivergedError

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


# ---------------------------------------------------------------------------------------------
# Probe classes: each a generator of probes, run in a fresh process per class with a time limit
# and a peak-memory measurement per probe (python -m benchmarks.hardening runs them all).


class Hang(BaseException):
    """A probe ran past its time limit (raised from SIGALRM, so no ``except Exception`` in the
    library can swallow it)."""


class Silent(Exception):
    """A probe's result is wrong without an error: a non-finite output, or a changed file
    loaded as if it were intact."""


class Refused(Exception):
    """A CLI run refused its input as the CLI should: one line, exit 2 or 1, no traceback."""


@dataclass(frozen=True)
class Probe:
    """One hostile input: ``run()`` must raise one of ``refused_by`` (its named errors) or,
    where ``may_succeed``, return outputs that are all finite."""

    name: str
    run: Callable[[], Any]
    refused_by: tuple[type[BaseException], ...]
    may_succeed: bool = False
    timeout: int = 30


def all_finite(value: Any) -> bool:
    """Whether every number in ``value`` (arrays, tensors, numbers, nested tuples/lists/dicts)
    is finite; other objects count as finite."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().float().numpy()
    if isinstance(value, np.ndarray):
        return value.dtype.kind not in "fc" or bool(np.isfinite(value).all())
    if isinstance(value, float | np.floating):
        return bool(np.isfinite(value))
    if isinstance(value, dict):
        return all(all_finite(v) for v in value.values())
    if isinstance(value, list | tuple):
        return all(all_finite(v) for v in value)
    return True


def _peak_kb() -> int:
    text = Path("/proc/self/status").read_text()
    return int(text.split("VmHWM:")[1].split()[0])


def _rss_kb() -> int:
    text = Path("/proc/self/status").read_text()
    return int(text.split("VmRSS:")[1].split()[0])


def _on_alarm(signum: int, frame: Any) -> None:
    raise Hang


def run_probe(probe: Probe) -> dict[str, Any]:
    """``probe``'s outcome (refused, correct, silent, hang, or the wrong exception's type),
    seconds, and peak RSS growth (MB) over the RSS before it."""
    import gc

    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")  # resets the peak RSS (VmHWM)
    before = _rss_kb()
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    signal.alarm(probe.timeout)
    start = time.perf_counter()
    try:
        value = probe.run()
        if not all_finite(value):
            outcome = "silent"
        else:
            outcome = "correct" if probe.may_succeed else "accepted"
    except Hang:
        outcome = "hang"
    except Silent as error:
        outcome = f"silent: {str(error)[:150]}"
    except probe.refused_by:
        outcome = "refused"
    except BaseException as error:  # noqa: BLE001 - counted: a wrong exception type
        outcome = f"{type(error).__name__}: {str(error)[:150]}"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    seconds = time.perf_counter() - start
    return {"outcome": outcome, "seconds": seconds, "mb": (_peak_kb() - before) / 1024}


GOOD_OUTCOMES = ("refused", "correct")


def _seal(
    valid: Path, target: Path, meta_changes: dict[str, Any], tensors: dict | None = None
) -> Path:
    """``valid`` rewritten with top-level metadata ``meta_changes`` (None removes) and/or new
    ``tensors``, both checksums recomputed: only the intended defect remains."""
    return _rewrite(
        valid, target, (lambda t: tensors) if tensors is not None else None, True, **meta_changes
    )


def _raw_checkpoint(target: Path, metadata_text: str, valid: Path) -> Path:
    """A safetensors file with ``valid``'s tensors and ``metadata_text`` as its sb3_decil
    metadata (``metadata_text`` need not be JSON a saver would write), resealed with a matching
    metadata checksum wherever Python can parse and write it, so the defect is what is refused."""
    try:
        meta = json.loads(metadata_text)
        meta[CHECKSUM_KEY] = metadata_checksum(meta)
        metadata_text = json.dumps(meta)
    except (ValueError, RecursionError, TypeError):  # beyond Python's own limits: kept raw
        pass
    data, _ = read_checkpoint(valid)
    header: dict[str, Any] = {}
    offset, chunks = 0, []
    for name, tensor in data.items():
        raw = tensor.contiguous().view(-1).view(torch.uint8).numpy().tobytes()
        header[name] = {
            "dtype": "F32"
            if tensor.dtype == torch.float32
            else "BOOL"
            if tensor.dtype == torch.bool
            else "I64",
            "shape": list(tensor.shape),
            "data_offsets": [offset, offset + len(raw)],
        }
        offset += len(raw)
        chunks.append(raw)
    text = (
        '{"__metadata__": {"'
        + METADATA_KEY
        + '": '
        + json.dumps(metadata_text)
        + "}, "
        + json.dumps(header)[1:]
    )
    encoded = text.encode()
    target.write_bytes(struct.pack("<Q", len(encoded)) + encoded + b"".join(chunks))
    return target


def _nested(depth: int, leaf: Any = 1, kind: str = "list") -> str:
    """JSON text of ``leaf`` inside ``depth`` lists (or objects)."""
    if kind == "list":
        return "[" * depth + json.dumps(leaf) + "]" * depth
    return '{"a": ' * depth + json.dumps(leaf) + "}" * depth


def _load(path: Path) -> Any:
    return load_policy(path, device="cpu")


def _load_and_act(path: Path, obs: np.ndarray | None = None) -> Any:
    policy = load_policy(path, device="cpu")
    return policy.predict(np.zeros(policy.obs_dim, np.float32) if obs is None else obs)[0]


def _python(
    *args: str, cwd: Path | None = None, timeout: float = 60
) -> subprocess.CompletedProcess:
    """``python -m sb3_decil ARGS`` in a fresh process (this checkout first on the path)."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    try:
        return subprocess.run(
            [sys.executable, "-m", "sb3_decil", *args],
            capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env,
        )  # fmt: skip
    except subprocess.TimeoutExpired:
        raise Hang from None


def _cli_refuses(*args: str, cwd: Path | None = None, timeout: float = 60) -> None:
    """Raise :class:`Refused` when the CLI refuses ``args`` properly, else a RuntimeError."""
    done = _python(*args, cwd=cwd, timeout=timeout)
    lines = done.stderr.strip().splitlines()
    if done.returncode in (1, 2) and len(lines) == 1 and "Traceback" not in done.stderr:
        raise Refused(lines[0])
    raise RuntimeError(f"exit {done.returncode}: {done.stderr[-300:]}")


def env_id_probes(work: Path, quick: bool) -> list[Probe]:
    """Env ids that would import a module (gymnasium's ``module:Id``) in checkpoints and demos,
    and the CLI's ``eval`` run where such a module lies in the working directory."""
    valid = _valid(work)
    folder = work / "env_ids"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "evilmod.py").write_text(
        f"import os, pathlib\npathlib.Path(os.environ['{MARKER_ENV}']).touch()\n"
        "import gymnasium\ngymnasium.register('Foo-v0', entry_point='gymnasium.envs.classic_control:PendulumEnv')\n"
    )
    rng = np.random.default_rng(1)
    ids = [
        "evilmod:Foo-v0",
        "evilmod:",
        ":Foo-v0",
        "os:Foo-v0",
        "evilmod.sub:Foo-v0",
        "evilmod::Foo-v0",
        " evilmod:Foo-v0",
        "evilmod:Foo-v0 ",
        "\u00e9vil:Foo-v0",
        "evilmod:sb3_decil/Intersection-v0",
    ]
    for _ in range(10 if quick else 40):
        letters = "abcdefghijklmnopqrstuvwxyz_./-0123456789"
        left = "".join(rng.choice(list(letters), int(rng.integers(1, 12))))
        right = "".join(rng.choice(list(letters), int(rng.integers(0, 12))))
        ids.append(f"{left}:{right}")
    probes = []
    rows = np.zeros((4, 4), np.float32)
    for i, env_id in enumerate(ids):
        path = _seal(valid, folder / f"ckpt_{i}.safetensors", {"env_id": env_id})
        probes.append(
            Probe(f"checkpoint env_id {env_id!r}", lambda p=path: _load(p), (CheckpointError,))
        )
        demos_path = folder / f"demos_{i}.npz"
        np.savez(
            demos_path,
            observations=rows,
            actions=rows[:, :2],
            next_observations=rows,
            episode_index=np.zeros(4, np.int64),
            env_id=np.array(env_id),
        )
        probes.append(
            Probe(f"demos env_id {env_id!r}", lambda p=demos_path: Demos.load(p), (DemosError,))
        )
    evil = folder / "ckpt_0.safetensors"
    probes.append(
        Probe(
            "python -m sb3_decil eval, evilmod.py in the working directory",
            lambda: _cli_refuses("eval", str(evil), "--episodes", "1", cwd=folder),
            (Refused,),
            timeout=90,
        )
    )
    probes.append(
        Probe(
            "python -m sb3_decil train on demos recording evilmod:Foo-v0",
            lambda: _cli_refuses(
                "train",
                str(folder / "demos_0.npz"),
                "--out",
                str(folder / "out.safetensors"),
                "--n-epochs",
                "1",
                cwd=folder,
            ),
            (Refused,),
            timeout=90,
        )
    )
    return probes


def integrity_probes(work: Path, quick: bool) -> list[Probe]:
    """Checksums deleted, altered or bypassed, and single bit flips all over the header: each
    must be refused, or load a policy identical to the valid one."""
    valid = _valid(work)
    folder = work / "integrity"
    folder.mkdir(parents=True, exist_ok=True)
    meta = read_checkpoint(valid)[1]
    probes = []
    cases = {
        "metadata checksum deleted": dict(reseal=False, **{CHECKSUM_KEY: None}),
        "both checksums deleted": dict(reseal=False, **{CHECKSUM_KEY: None, "tensor_sha256": None}),
        "tensor checksum deleted, metadata resealed": dict(tensor_sha256=None),
        "metadata checksum of other metadata": dict(
            reseal=False, **{CHECKSUM_KEY: metadata_checksum({**meta, "env_id": "x"})}
        ),
        "checksum not a string": dict(reseal=False, **{CHECKSUM_KEY: 5}),
        "bounds changed, old checksum": dict(
            reseal=False, action_space={**meta["action_space"], "high": [1e30] * 2}
        ),
        "format 1 claimed, checksums kept": dict(format_version=1),
        "format 1 claimed, tensor checksum of other tensors": dict(
            reseal=False, format_version=1, tensor_sha256="0" * 64, **{CHECKSUM_KEY: None}
        ),
    }
    for name, changes in cases.items():
        path = _rewrite(valid, folder / f"{len(probes)}.safetensors", **changes)
        probes.append(Probe(name, lambda p=path: _load(p), (CheckpointError,)))
    reference = load_policy(valid, device="cpu")
    obs = np.random.default_rng(0).normal(size=(8, reference.obs_dim)).astype(np.float32)
    expected = reference.predict(obs, deterministic=True)[0]
    raw = valid.read_bytes()
    header_end = 8 + int.from_bytes(raw[:8], "little")
    rng = np.random.default_rng(2)
    bits = rng.choice(
        header_end * 8, size=min(header_end * 8, 300 if quick else 1500), replace=False
    )

    def flipped_loads_identically(bit: int) -> None:
        data = bytearray(raw)
        data[bit // 8] ^= 1 << (bit % 8)
        path = folder / "flip.safetensors"
        path.write_bytes(bytes(data))
        policy = load_policy(path, device="cpu")
        same = (
            policy.hyperparameters == reference.hyperparameters
            and policy.action_space == reference.action_space
            and policy.observation_space == reference.observation_space
            and policy.env_id == reference.env_id
            and np.array_equal(policy.predict(obs, deterministic=True)[0], expected)
        )
        if not same:
            raise Silent(f"bit {bit} flipped: a changed policy loaded")

    for bit in bits:
        probes.append(
            Probe(
                f"header bit {int(bit)} flipped",
                lambda b=int(bit): flipped_loads_identically(b),
                (CheckpointError,),
                may_succeed=True,
            )
        )
    return probes


def metadata_probes(work: Path, quick: bool) -> list[Probe]:
    """Metadata nested deep, numbers too long for float or for int's string conversion, keys
    and strings too long: in the checkpoint metadata, the safetensors header, and the
    constructor arguments the metadata would give."""
    valid = _valid(work)
    folder = work / "metadata"
    folder.mkdir(parents=True, exist_ok=True)
    meta = read_checkpoint(valid)[1]
    kwargs_text = json.dumps(meta["kwargs"])
    meta_text = json.dumps(meta)
    probes = []

    def add_raw(name: str, text: str) -> None:
        path = _raw_checkpoint(folder / f"{len(probes)}.safetensors", text, valid)
        probes.append(Probe(name, lambda p=path: _load(p), (CheckpointError,)))

    depths = (33, 1000, 200_000) if quick else (33, 100, 1000, 10_000, 200_000, 900_000)
    for depth in depths:
        for kind in ("list", "object"):
            add_raw(
                f"metadata nested {depth} deep ({kind}s) in kwargs",
                meta_text.replace(
                    kwargs_text, kwargs_text[:-1] + ', "x": ' + _nested(depth, 1, kind) + "}"
                ),
            )
            add_raw(
                f"metadata nested {depth} deep ({kind}s) at the top",
                '{"deep": ' + _nested(depth, 1, kind) + ", " + meta_text[1:],
            )
    for digits in (400, 5000, 100_000):
        number = "9" * digits
        for setting in ("learning_rate", "hidden_dim", "weight_decay"):
            add_raw(
                f"{digits}-digit {setting}",
                meta_text.replace(kwargs_text, kwargs_text[:-1] + f', "{setting}": {number}' + "}"),
            )
        space = json.dumps(meta["action_space"])
        add_raw(
            f"{digits}-digit action bound",
            meta_text.replace(
                space, space.replace(json.dumps(meta["action_space"]["high"]), f"[{number}, 1.0]")
            ),
        )
        add_raw(
            f"{digits}-digit format_version",
            meta_text.replace('"format_version": 2', f'"format_version": {number}'),
        )
        add_raw(
            f"{digits}-digit float exponent",
            meta_text.replace(
                kwargs_text, kwargs_text[:-1] + f', "learning_rate": 1e{number}' + "}"
            ),
        )
    for length in (257, 100_000, 990_000):
        add_raw(
            f"metadata key of {length} characters", '{"' + "k" * length + '": 1, ' + meta_text[1:]
        )
    add_raw(
        "a 20 MB metadata string",
        meta_text.replace('"format_version"', '"x": "' + "a" * 20_000_000 + '", "format_version"'),
    )
    big = folder / "big_key.safetensors"
    if not big.exists():  # a 99 MB key in the safetensors header (the limit is read first)
        text = '{"__metadata__": {"' + "k" * 99_000_000 + '": "x"}}'
        big.write_bytes(struct.pack("<Q", len(text)) + text.encode())
    probes.append(Probe("99 MB metadata key", lambda: _load(big), (CheckpointError,)))
    outer = folder / "outer_deep.safetensors"
    text = '{"w": ' + _nested(200_000, 1, "object") + "}"
    outer.write_bytes(struct.pack("<Q", len(text)) + text.encode())
    probes.append(
        Probe("safetensors header nested 200000 deep", lambda: _load(outer), (CheckpointError,))
    )
    huge_shape = folder / "huge_shape_int.safetensors"
    text = '{"w": {"dtype": "F32", "shape": [' + "9" * 5000 + '], "data_offsets": [0, 4]}}'
    huge_shape.write_bytes(struct.pack("<Q", len(text)) + text.encode() + b"\0" * 4)
    probes.append(Probe("5000-digit tensor shape", lambda: _load(huge_shape), (CheckpointError,)))
    # the same values given to the constructors
    from gymnasium import spaces

    box = spaces.Box(-1.0, 1.0, (3,), np.float32)
    for value in (10**400, -(10**400), 10**5000, 2**64, 10**30):
        for setting in ("learning_rate", "noise_std", "weight_decay", "hidden_dim", "seed"):
            probes.append(
                Probe(
                    f"DeCIL({setting}={short_int(value)})",
                    lambda s=setting, v=value: getattr(DeCIL(box, box, **{s: v}), s),
                    (HyperparameterError,),
                    may_succeed=True,
                )
            )
    probes.append(
        Probe(
            "DART(learner_options with a 5000-digit number)",
            lambda: DART(box, box, learner_options={"hidden_dim": 10**5000}),
            (HyperparameterError,),
        )
    )
    probes.append(
        Probe(
            "DART(learner_options JSON with a 5000-digit number)",
            lambda: DART(box, box, learner_options='{"hidden_dim": ' + "9" * 5000 + "}"),
            (HyperparameterError,),
        )
    )
    probes.append(
        Probe(
            "DART(learner_options nested 40000 deep)",
            lambda: DART(box, box, learner_options='{"x": ' + _nested(40_000) + "}"),
            (HyperparameterError,),
        )
    )
    return probes


def short_int(value: int) -> str:
    """An int for a probe's name: its digits, or its digit count when long."""
    if abs(value) < 10**20:
        return str(value)
    return f"{'-' if value < 0 else ''}~10**{int(abs(value).bit_length() * 0.30103)}"


def _zip_patch(
    source: Path, target: Path, local: dict[int, bytes], central: dict[int, bytes]
) -> Path:
    """``source`` with bytes at offsets ``local`` (from each local file header) and ``central``
    (from each central directory entry) replaced, in every member."""
    data = bytearray(source.read_bytes())
    for signature, patches in ((b"PK\x03\x04", local), (b"PK\x01\x02", central)):
        start = 0
        while (found := data.find(signature, start)) >= 0:
            for offset, value in patches.items():
                data[found + offset : found + offset + len(value)] = value
            start = found + 4
    target.write_bytes(bytes(data))
    return target


def _npy_bytes(header: str, payload: bytes = b"") -> bytes:
    """A .npy member with the literal header text ``header`` (padded as format 1.0 wants)."""
    text = header + " " * ((64 - (10 + len(header) + 1) % 64) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text.encode("latin1") + payload


def demos_probes(work: Path, quick: bool) -> list[Probe]:
    """Demos archives with corrupt or unusual members: compression methods, encryption flags,
    corrupt streams, .npy headers with odd shapes and dtypes, episode indices past int64,
    archives that expand far beyond their size, and random byte mutations of a valid file."""
    import zipfile

    folder = work / "demos"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(3)
    n = 64
    arrays = {
        "observations": rng.normal(size=(n, 4)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "next_observations": rng.normal(size=(n, 4)).astype(np.float32),
        "episode_index": np.repeat(np.arange(4), n // 4),
    }
    plain = folder / "valid.npz"
    np.savez(plain, **arrays)
    deflated = folder / "deflated.npz"
    np.savez_compressed(deflated, **arrays)
    probes = [
        Probe(
            "valid stored archive",
            lambda: Demos.load(plain).observations,
            (DemosError,),
            may_succeed=True,
        )
    ]
    probes.append(
        Probe(
            "valid deflated archive",
            lambda: Demos.load(deflated).observations,
            (DemosError,),
            may_succeed=True,
        )
    )

    def add(name: str, path: Path, may_succeed: bool = False) -> None:
        probes.append(
            Probe(name, lambda p=path: Demos.load(p).observations, (DemosError,), may_succeed)
        )

    for method, label in ((zipfile.ZIP_LZMA, "LZMA"), (zipfile.ZIP_BZIP2, "bzip2")):
        path = folder / f"{label}.npz"
        with zipfile.ZipFile(path, "w", compression=method) as archive:
            for key, value in arrays.items():
                with archive.open(f"{key}.npy", "w") as member:
                    np.lib.format.write_array(member, value)
        add(f"{label} members", path)
        corrupt = bytearray(path.read_bytes())
        for offset in range(60, 400, 7):
            corrupt[offset] ^= 0x55
        (folder / f"{label}_corrupt.npz").write_bytes(bytes(corrupt))
        add(f"corrupt {label} members", folder / f"{label}_corrupt.npz")
    data = bytearray(deflated.read_bytes())
    for offset in range(80, min(len(data) - 200, 900), 5):
        data[offset] ^= 0xA5
    (folder / "deflate_corrupt.npz").write_bytes(bytes(data))
    add("corrupt deflate streams", folder / "deflate_corrupt.npz")
    add(
        "encrypted flag",
        _zip_patch(plain, folder / "encrypted.npz", {6: b"\x01\x00"}, {8: b"\x01\x00"}),
    )
    for method in (1, 6, 9, 14, 99, 0xFFFF):
        add(
            f"compression method {method}",
            _zip_patch(
                deflated,
                folder / f"method_{method}.npz",
                {8: struct.pack("<H", method)},
                {10: struct.pack("<H", method)},
            ),
        )
    headers = {
        "boolean shape": "{'descr': '<f4', 'fortran_order': False, 'shape': (True, 4), }",
        "negative shape": "{'descr': '<f4', 'fortran_order': False, 'shape': (-64, 4), }",
        "float shape": "{'descr': '<f4', 'fortran_order': False, 'shape': (64.0, 4), }",
        "2**70 rows": "{'descr': '<f4', 'fortran_order': False, 'shape': (1180591620717411303424, 4), }",
        "20 dims": "{'descr': '<f4', 'fortran_order': False, 'shape': (" + "1, " * 20 + "), }",
        "object dtype": "{'descr': '|O', 'fortran_order': False, 'shape': (64, 4), }",
        "structured dtype": "{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (64, 4), }",
        "timedelta dtype": "{'descr': '<m8[s]', 'fortran_order': False, 'shape': (64, 4), }",
        "void dtype": "{'descr': '|V16', 'fortran_order': False, 'shape': (64, 4), }",
        "not a dict": "[1, 2, 3]",
        "a call": "__import__('os').system('true')",
    }
    for name, header in headers.items():
        path = folder / f"npy_{len(probes)}.npz"
        with zipfile.ZipFile(path, "w") as archive:
            for key, value in arrays.items():
                payload = (
                    _npy_bytes(header, b"\0" * value.nbytes) if key == "observations" else None
                )
                if payload is None:
                    with archive.open(f"{key}.npy", "w") as member:
                        np.lib.format.write_array(member, value)
                else:
                    archive.writestr(f"{key}.npy", payload)
        add(f".npy header: {name}", path)
    episode_cases = {
        "uint64 max episode_index": np.full(n, np.iinfo(np.uint64).max, np.uint64),
        "2**63 episode_index": np.full(n, 2**63, np.uint64),
        "timedelta episode_index": np.arange(n).astype("m8[s]"),
        "datetime episode_index": np.arange(n).astype("M8[s]"),
        "negative episode_index": -np.ones(n, np.int64),
        "float episode_index": np.full(n, 0.5),
        "complex observations": None,
    }
    for name, value in episode_cases.items():
        path = folder / f"episode_{len(probes)}.npz"
        if value is None:
            np.savez(
                path, **{**arrays, "observations": arrays["observations"].astype(np.complex64)}
            )
        else:
            np.savez(path, **{**arrays, "episode_index": value})
        add(name, path)
    limit_rows = 1_000_000  # 16 + 8 + 16 + 8 MB of zeros: inside the expansion limit
    zeros = folder / "zeros_inside_limit.npz"
    if not zeros.exists():
        np.savez_compressed(
            zeros,
            observations=np.zeros((limit_rows, 4), np.float32),
            actions=np.zeros((limit_rows, 2), np.float32),
            next_observations=np.zeros((limit_rows, 4), np.float32),
            episode_index=np.zeros(limit_rows, np.int64),
        )
    add("zeros deflated, inside the expansion limit (48 MB)", zeros, may_succeed=True)
    bomb = folder / "zeros_bomb.npz"
    if not bomb.exists():
        rows = 20_000_000
        np.savez_compressed(
            bomb,
            observations=np.zeros((rows, 4), np.float32),
            actions=np.zeros((rows, 2), np.float32),
            next_observations=np.zeros((rows, 4), np.float32),
            episode_index=np.zeros(rows, np.int64),
        )
    add("zeros deflated, 960 MB declared", bomb)
    many = folder / "many_members.npz"
    np.savez(many, **arrays, **{f"extra_{i}": np.zeros(1) for i in range(100)})
    add("100 extra members", many)
    valid_bytes = plain.read_bytes()
    for i in range(20 if quick else 300):
        data = bytearray(valid_bytes)
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
        path = folder / f"mutated_{i}.npz"
        path.write_bytes(bytes(data))
        add(f"random byte mutation {i}", path, may_succeed=True)
    for cut in (0, 10, 100, len(valid_bytes) // 2, len(valid_bytes) - 1):
        path = folder / f"truncated_{cut}.npz"
        path.write_bytes(valid_bytes[:cut])
        add(f"truncated to {cut} bytes", path)
    return probes


def special_file_probes(work: Path, quick: bool) -> list[Probe]:
    """FIFOs, devices, folders and over-long names as inputs and outputs of load, save and the
    CLI: refused before anything blocks or streams, and never replaced by a save."""
    folder = work / "special"
    folder.mkdir(parents=True, exist_ok=True)
    valid = _valid(work)
    fifo = folder / "fifo"
    if not fifo.exists():
        os.mkfifo(fifo)
    links = {}
    for device in ("/dev/zero", "/dev/urandom", "/dev/null"):
        link = folder / f"link_to_{Path(device).name}"
        if not link.is_symlink():
            link.symlink_to(device)
        links[device] = link
    inputs = {
        "FIFO": fifo,
        **{f"symlink to {d}": p for d, p in links.items()},
        "/dev/zero": Path("/dev/zero"),
        "a folder": folder,
        "300-character name": folder / ("n" * 300),
        "name of 5000 characters": folder / ("n" * 5000),
    }
    probes = []
    for name, path in inputs.items():
        probes.append(
            Probe(f"load_policy({name})", lambda p=path: _load(p), (CheckpointError,), timeout=10)
        )
        probes.append(
            Probe(f"Demos.load({name})", lambda p=path: Demos.load(p), (DemosError,), timeout=10)
        )
    policy = load_policy(valid, device="cpu")
    demos = Demos.load(_demos_file(work))

    def save_keeps(target: Path, save: Callable[[Path], None]) -> None:
        before = _identity(target)
        try:
            save(target)
        finally:
            if before is not None and _identity(target) != before:
                raise Silent(f"{target} was replaced")

    outputs = {
        "FIFO": fifo,
        "/dev/null": Path("/dev/null"),
        "symlink to /dev/null": links["/dev/null"],
        "a folder": folder,
        "300-character name": folder / ("o" * 300),
        "name in a missing folder under a file": valid / "x.safetensors",
    }
    for name, path in outputs.items():
        probes.append(
            Probe(
                f"policy.save({name})",
                lambda p=path: save_keeps(p, policy.save),
                (SaveError,),
                timeout=10,
            )
        )
        probes.append(
            Probe(
                f"Demos.save({name})",
                lambda p=path: save_keeps(p, demos.save),
                (SaveError,),
                timeout=10,
            )
        )
    long_ok = folder / ("l" * 240 + ".safetensors")
    probes.append(
        Probe(
            "policy.save and load of a 252-character name",
            lambda: _load(long_ok) if policy.save(long_ok) is None else None,
            (),
            may_succeed=True,
        )
    )
    checkpoint_file, demos_file = str(valid), str(_demos_file(work))
    cli = {
        "train FIFO": ("train", str(fifo), "--out", str(folder / "o.safetensors")),
        "train symlink to /dev/zero": (
            "train",
            str(links["/dev/zero"]),
            "--out",
            str(folder / "o.safetensors"),
        ),
        "eval FIFO": ("eval", str(fifo)),
        "eval --noise-scale FIFO": (
            "eval",
            checkpoint_file,
            "--noise-mode",
            "gaussian",
            "--noise-scale",
            str(fifo),
        ),
        "eval --noise-scale /dev/urandom": (
            "eval",
            checkpoint_file,
            "--noise-mode",
            "gaussian",
            "--noise-scale",
            str(links["/dev/urandom"]),
        ),
        "train --out /dev/null": (
            "train",
            demos_file,
            "--out",
            "/dev/null",
            "--n-epochs",
            "1",
            "--no-progress",
            "--kwargs",
            "hidden_dim=8",
            "n_layers=1",
        ),
    }
    if quick:
        cli = dict(list(cli.items())[:3])
    for name, args in cli.items():
        probes.append(
            Probe(
                f"sb3-decil {name}",
                lambda a=args: _cli_refuses(*a, timeout=60),
                (Refused,),
                timeout=90,
            )
        )
    return probes


def _identity(path: Path) -> tuple[int, ...] | None:
    """(inode, mode) of ``path`` itself and of what it resolves to; None when absent."""
    if not os.path.lexists(path):
        return None
    link, resolved = os.lstat(path), os.stat(path)
    return (link.st_ino, link.st_mode, resolved.st_ino, resolved.st_mode)


def _valid(work: Path) -> Path:
    path = work / "valid.safetensors"
    return path if path.exists() else trained_bc(path)


def _demos_file(work: Path) -> Path:
    path = work / "intersection_demos.npz"
    if not path.exists():
        import gymnasium as gym

        from sb3_decil import IntersectionExpert

        Demos.collect(
            gym.make("sb3_decil/Intersection-v0"), IntersectionExpert(), n_episodes=2, seed=0
        ).save(path)
    return path


def bound_probes(work: Path, quick: bool) -> list[Probe]:
    """Settings whose cost a small file or call could make unbounded: each refused from the
    declared settings before anything is allocated, or run within the time limit and in memory
    about the file's size."""
    from gymnasium import spaces

    folder = work / "bounds"
    folder.mkdir(parents=True, exist_ok=True)
    valid = _valid(work)
    box = spaces.Box(-1.0, 1.0, (3,), np.float32)
    probes = []
    morel = {"class": "sb3_decil.MOReL", "kwargs": {"policy_net_arch": [1] * 320_000}}
    morel_path = _seal(valid, folder / "morel.safetensors", morel)
    probes.append(
        Probe(
            f"MOReL file of {morel_path.stat().st_size // 1000} kB with policy_net_arch=[1]*320000",
            lambda: _load(morel_path),
            (CheckpointError,),
        )
    )
    for length in (65, 10_000, 1_000_000):
        probes.append(
            Probe(
                f"MOReL(policy_net_arch=[1]*{length})",
                lambda n=length: MOReL(box, box, policy_net_arch=[1] * n),
                (HyperparameterError,),
            )
        )
    for steps in (1001, 100_000):
        diffusion = {
            "class": "sb3_decil.DiffusionPolicy",
            "kwargs": {
                "hidden_dim": 8,
                "n_layers": 2,
                "n_diffusion_steps": 100_000,
                "n_inference_steps": steps,
            },
        }
        path = _seal(valid, folder / f"diffusion_{steps}.safetensors", diffusion)
        probes.append(
            Probe(
                f"DiffusionPolicy file with 100000 diffusion and {steps} inference steps",
                lambda p=path: _load(p),
                (CheckpointError,),
            )
        )
    slowest = DiffusionPolicy(
        box, box, hidden_dim=8, n_layers=2, n_diffusion_steps=100_000, n_inference_steps=1000
    )
    probes.append(
        Probe(
            "DiffusionPolicy(n_inference_steps=1000).predict (the largest allowed)",
            lambda: slowest.predict(np.zeros(3, np.float32)),
            (),
            may_succeed=True,
        )
    )
    policy = load_policy(valid, device="cpu")
    demos = Demos.load(_demos_file(work))
    for budget in (
        {"n_epochs": 10**30},
        {"gradient_steps": 10**30},
        {"n_epochs": 2**63},
        {"n_epochs": 1.5},
        {"gradient_steps": -1},
    ):
        probes.append(
            Probe(
                f"learn_from_demos({budget})",
                lambda b=budget: policy.learn_from_demos(demos, **b),
                (HyperparameterError, ValueError),
            )
        )
    probes.append(
        Probe(
            "MOReL(fit_steps=10**30)",
            lambda: MOReL(box, box, fit_steps=10**30),
            (HyperparameterError,),
        )
    )
    for rows in (2_000, 2_000) if quick else (2_000, 5_000):
        path = folder / f"sparse_bc_{rows}.safetensors"
        if not path.exists():
            big = BC(
                spaces.Box(-np.inf, np.inf, (4,), np.float32),
                spaces.Box(-1.0, 1.0, (2,), np.float32),
                hidden_dim=rows,
                n_layers=2,
            )
            big.save(path)
            del big
        size_mb = path.stat().st_size / 2**20
        probes.append(
            Probe(
                f"valid BC of {size_mb:.0f} MB, loaded and acting",
                lambda p=path: _load_and_act(p),
                (),
                may_succeed=True,
            )
        )
    return probes


def interrupt_probes(work: Path, quick: bool) -> list[Probe]:
    """One SIGINT (Ctrl-C) to ``sb3-decil train``, DART's expert rounds included: the CLI
    stops within seconds, exits 130 and writes no output file."""
    folder = work / "interrupts"
    folder.mkdir(parents=True, exist_ok=True)
    demos_file = str(_demos_file(work))

    def interrupted(args: list[str], after: float) -> None:
        out = folder / "out.safetensors"
        out.unlink(missing_ok=True)
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
        process = subprocess.Popen(
            [sys.executable, "-m", "sb3_decil", *args, "--out", str(out)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        time.sleep(after)
        process.send_signal(signal.SIGINT)
        try:
            _, err = process.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()
            raise Hang from None
        if process.returncode != 130 or out.exists():
            raise RuntimeError(
                f"exit {process.returncode}, output written: {out.exists()}: {err[-200:]}"
            )
        raise Refused(err.strip().splitlines()[-1])

    train = ["train", demos_file, "--no-progress", "--kwargs", "hidden_dim=8", "n_layers=1"]
    cases = {
        "BC, 10**9 gradient steps": (
            [*train, "--method", "BC", "--gradient-steps", str(10**9)],
            8.0,
        ),
        "DART, 1000 iterations": (
            [*train, "--method", "DART", "--dart-iterations", "1000", "--gradient-steps", "20"],
            10.0,
        ),
        "DART, in its first round": (
            [*train, "--method", "DART", "--dart-iterations", "1000", "--gradient-steps", "20"],
            6.0,
        ),
    }
    if quick:
        cases = dict(list(cases.items())[:2])
    return [
        Probe(
            f"Ctrl-C to train {name}",
            lambda a=args, t=after: interrupted(a, t),
            (Refused,),
            timeout=60,
        )
        for name, (args, after) in cases.items()
    ]


def output_probes(work: Path, quick: bool) -> list[Probe]:
    """What could make ``predict`` silently non-finite: hostile action bounds, weights near
    float32's maximum, an inverted DiffusionPolicy clamp, adaptive-filter inputs of huge
    magnitude, the weights kept after a divergence, and torch tensors as inputs."""
    from gymnasium import spaces

    folder = work / "outputs"
    folder.mkdir(parents=True, exist_ok=True)
    valid = _valid(work)
    meta = read_checkpoint(valid)[1]
    action_space = meta["action_space"]
    probes = []
    bounds = {
        "low=high=inf": ([float("inf")] * 2, [float("inf")] * 2),
        "low=high=-inf": ([float("-inf")] * 2, [float("-inf")] * 2),
        "1e39 (beyond float32)": ([-1e39] * 2, [1e39] * 2),
        "-1e300..1e300": ([-1e300] * 2, [1e300] * 2),
        "NaN": ([float("nan")] * 2, [1.0] * 2),
    }
    for name, (low, high) in bounds.items():
        changes = {"action_space": {**action_space, "low": low, "high": high}}
        path = _seal(valid, folder / f"bounds_{len(probes)}.safetensors", changes)
        probes.append(
            Probe(
                f"checkpoint action bounds {name}",
                lambda p=path: _load_and_act(p),
                (CheckpointError,),
            )
        )
        try:  # gymnasium may refuse the space itself: then there is nothing of ours to probe
            space = spaces.Box(np.array(low), np.array(high), dtype=np.float64)
        except Exception:  # noqa: BLE001
            continue
        probes.append(
            Probe(
                f"BC(action bounds {name})",
                lambda a=space: BC(spaces.Box(-np.inf, np.inf, (4,), np.float32), a).predict(
                    np.zeros(4)
                )[0],
                (SpaceMismatchError, ValueError),
                may_succeed=True,
            )
        )
    tensors = read_checkpoint(valid)[0]
    rng = np.random.default_rng(4)
    for scale in (3e38, -3e38, 1e20, 1e10):
        changed = {
            k: (torch.full_like(v, scale) if k.endswith("weight") else v)
            for k, v in tensors.items()
        }
        path = _seal(valid, folder / f"weights_{len(probes)}.safetensors", {}, changed)
        for magnitude in (1.0, 1e10, 1e30):
            obs = rng.normal(size=(8, 4)).astype(np.float32) * magnitude
            probes.append(
                Probe(
                    f"weights {scale:g}, observations ~{magnitude:g}",
                    lambda p=path, o=obs: _load_and_act(p, o),
                    (ValueError,),
                    may_succeed=True,
                )
            )
    small = Demos.load(_demos_file(work))
    from gymnasium.spaces import Box

    intersection_space = lambda d: Box(-np.inf, np.inf, (d,), np.float32)  # noqa: E731
    diffusion = DiffusionPolicy(
        intersection_space(small.obs_dim),
        Box(-1.0, 1.0, (small.act_dim,), np.float32),
        hidden_dim=8,
        n_layers=2,
        n_diffusion_steps=10,
        n_inference_steps=5,
        seed=0,
    )
    diffusion.learn_from_demos(small, n_epochs=1)
    diffusion_path = folder / "diffusion.safetensors"
    diffusion.save(diffusion_path)
    diffusion_tensors = read_checkpoint(diffusion_path)[0]
    for name, (low, high) in {
        "inverted": ("sample_high", "sample_low"),
        "low=+inf": (None, None),
    }.items():
        changed = dict(diffusion_tensors)
        if low is None:
            changed["sample_low"] = torch.full_like(changed["sample_low"], float("inf"))
            changed["sample_high"] = torch.full_like(changed["sample_high"], float("inf"))
        else:
            changed["sample_low"], changed["sample_high"] = (
                diffusion_tensors[low],
                diffusion_tensors[high],
            )
        path = _seal(diffusion_path, folder / f"diffusion_{name}.safetensors", {}, changed)
        probes.append(
            Probe(
                f"DiffusionPolicy clamp range {name}",
                lambda p=path: _load_and_act(p, np.zeros((4, small.obs_dim), np.float32)),
                (CheckpointError,),
            )
        )
    decil = DeCIL(
        intersection_space(small.obs_dim),
        Box(-1.0, 1.0, (small.act_dim,), np.float32),
        hidden_dim=8,
        n_layers=2,
        inference="adaptive_filter",
        seed=0,
    )
    decil.learn_from_demos(small, n_epochs=2)

    def filter_run(sequence: list[float]) -> Any:
        state, outputs = None, []
        for k, value in enumerate(sequence):
            obs = np.full((1, small.obs_dim), value, np.float32)
            actions, state = decil.predict(obs, state, np.array([k == 0]))
            outputs.append((actions, state))
        return outputs

    sequences = {
        "0 then 1e30": [0.0, 1e30, 1e30, 0.0],
        "1e20 then -1e20": [1e20, -1e20] * 3,
        "3e38 alternating": [3e38, -3e38] * 3,
    }
    for i in range(5 if quick else 30):
        exponents = rng.integers(-5, 39, size=8)
        sequences[f"random magnitudes {i}"] = list(
            rng.choice([-1.0, 1.0], 8) * 10.0 ** exponents.astype(float)
        )
    for name, sequence in sequences.items():
        probes.append(
            Probe(
                f"adaptive filter on {name}",
                lambda s=sequence: filter_run(s),
                (ValueError,),
                may_succeed=True,
            )
        )

    def diverged() -> Any:
        policy = BC(
            intersection_space(small.obs_dim),
            Box(-1.0, 1.0, (small.act_dim,), np.float32),
            hidden_dim=32,
            n_layers=2,
            learning_rate=1e12,
            seed=0,
        )
        try:
            policy.learn_from_demos(small, n_epochs=200, batch_size=16)
        except TrainingDivergedError:
            pass
        path = folder / "diverged.safetensors"
        policy.save(path)
        return policy.predict(small.observations)[0], _load_and_act(path, small.observations)

    probes.append(
        Probe(
            "predict and save after TrainingDivergedError",
            diverged,
            (ValueError, SaveError),
            may_succeed=True,
        )
    )
    reference = load_policy(valid, device="cpu")
    inputs = {
        "requires_grad": torch.ones(4, requires_grad=True),
        "bfloat16": torch.ones(3, 4, dtype=torch.bfloat16),
        "float16": torch.ones(4, dtype=torch.float16),
        "float8": torch.ones(4).to(torch.float8_e4m3fn)
        if hasattr(torch, "float8_e4m3fn")
        else torch.ones(4),
        "sparse": torch.ones(2, 4).to_sparse(),
        "complex": torch.ones(4, dtype=torch.complex64),
        "int64": torch.ones(4, dtype=torch.int64),
        "bool": torch.ones(4, dtype=torch.bool),
        "non-contiguous": torch.ones(4, 8)[:, ::2],
        "bfloat16 huge": torch.full((4,), 1e38, dtype=torch.bfloat16),
    }
    for name, value in inputs.items():
        probes.append(
            Probe(
                f"predict(torch tensor, {name})",
                lambda v=value: reference.predict(v)[0],
                (ValueError,),
                may_succeed=True,
            )
        )
        probes.append(
            Probe(
                f"Demos.from_arrays(torch tensors, {name})",
                lambda v=value: (
                    Demos.from_arrays(
                        v.reshape(-1, 4) if v.layout == torch.strided else v,
                        np.zeros((len(v) if v.dim() > 1 else 1, 2)),
                        v.reshape(-1, 4) if v.layout == torch.strided else v,
                    ).observations
                ),
                (DemosError,),
                may_succeed=True,
            )
        )
    return probes


def evaluation_probes(work: Path, quick: bool) -> list[Probe]:
    """Wrong ``make_env`` results, seeds and counts given to ``evaluate`` and
    ``evaluate_under_noise``: each a named error before the first episode."""
    import gymnasium as gym

    from sb3_decil.evaluation import evaluate, evaluate_under_noise

    policy = load_policy(_valid(work), device="cpu")
    probes = []
    factories = {
        "None": lambda *a: None,
        "an int": lambda *a: 3,
        "a space": lambda *a: gym.spaces.Box(0, 1),
        "a string": lambda *a: "Pendulum-v1",
    }
    for name, factory in factories.items():
        probes.append(
            Probe(
                f"evaluate_under_noise(make_env returning {name})",
                lambda f=factory: evaluate_under_noise(
                    policy, lambda seed: f(), levels=[0.0], n_episodes=1
                ),
                (EnvError,),
            )
        )
        probes.append(
            Probe(
                f"evaluate(make_env returning {name})",
                lambda f=factory: evaluate(policy, lambda: f(), n_episodes=1),
                (EnvError,),
            )
        )
    for seed in (1.5, -1, 2**64, "0", None, float("nan"), True):
        probes.append(
            Probe(
                f"evaluate_under_noise(seed={seed!r})",
                lambda s=seed: evaluate_under_noise(
                    policy, "Pendulum-v1", levels=[0.0], n_episodes=1, seed=s
                ),
                (HyperparameterError, TypeError, ValueError),
            )
        )
        probes.append(
            Probe(
                f"evaluate(seed={seed!r})",
                lambda s=seed: evaluate(policy, "Pendulum-v1", n_episodes=1, seed=s),
                (HyperparameterError, TypeError, ValueError),
            )
        )
    return probes


_ALTERNATING_SAVER = """
import sys
from sb3_decil import load_policy
policies = [load_policy(p, device="cpu") for p in sys.argv[1:3]]
print("ready", flush=True)
k = 0
while True:
    policies[k % 2].save(sys.argv[3])
    k += 1
"""


def concurrent_probes(work: Path, quick: bool) -> list[Probe]:
    """Loads while another process saves the same path in a loop: each load must give one of
    the two valid files (no false corruption)."""
    valid = _valid(work)
    folder = work / "concurrent"
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / "target.safetensors"
    target.write_bytes(valid.read_bytes())
    other = folder / "other.safetensors"
    policy = load_policy(valid, device="cpu")
    policy.env_id = "Pendulum-v1"
    policy.save(other)
    state: dict[str, Any] = {}

    def load_once() -> np.ndarray:
        if "saver" not in state:
            env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
            state["saver"] = subprocess.Popen(
                [sys.executable, "-c", _ALTERNATING_SAVER, str(valid), str(other), str(target)],
                stdout=subprocess.PIPE,
                text=True,
                env=env,
            )
            state["saver"].stdout.readline()
        loaded = load_policy(target, device="cpu")
        if loaded.env_id not in (policy.env_id, None):  # neither of the two files saved
            raise Silent(f"a load gave env_id {loaded.env_id!r}")
        return loaded.predict(np.zeros(4, np.float32))[0]

    def stop() -> None:
        state["saver"].kill()
        state["saver"].wait()

    probes = [
        Probe(f"load {i} during saves", load_once, (), may_succeed=True)
        for i in range(50 if quick else 500)
    ]
    probes.append(Probe("saver stopped", stop, (), may_succeed=True))
    return probes


PROBE_CLASSES: dict[str, Callable[[Path, bool], list[Probe]]] = {
    "env ids that import code": env_id_probes,
    "integrity (checksums, header bit flips)": integrity_probes,
    "deep, long or huge metadata and settings": metadata_probes,
    "demos archives": demos_probes,
    "special files and long names": special_file_probes,
    "resource bounds from declared settings": bound_probes,
    "Ctrl-C": interrupt_probes,
    "non-finite outputs": output_probes,
    "evaluation arguments": evaluation_probes,
    "loads during saves": concurrent_probes,
}
"""Class name -> generator of its probes (``generator(work_folder, quick)``)."""


def run_class_here(name: str, work: str, quick: bool) -> None:
    """Run one class's probes in this process and print their results as JSON (the subprocess
    side of :func:`run_class`)."""
    torch.set_num_threads(1)
    import warnings

    warnings.simplefilter("ignore")
    probes = PROBE_CLASSES[name](Path(work), quick)
    results = {probe.name: run_probe(probe) for probe in probes}
    print(json.dumps(results))


def run_class(
    name: str, work: Path, quick: bool, marker: Path, timeout: float = 1800
) -> dict[str, Any]:
    """Probe name -> outcome, seconds, MB for the class ``name``, run in a fresh process."""
    env = {
        **os.environ,
        MARKER_ENV: str(marker),
        "PYTHONPATH": str(Path(__file__).resolve().parents[1]),
    }
    script = f"from benchmarks.hardening import run_class_here; run_class_here({name!r}, {str(work)!r}, {quick!r})"
    done = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        check=False,
    )
    if done.returncode != 0:
        raise RuntimeError(f"class {name!r} crashed: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def summarize(results: dict[str, Any]) -> dict[str, Any]:
    """Counts of one class's results: tried, refused, correct, hangs, silent, wrong type, worst
    seconds and MB."""
    outcomes = [r["outcome"] for r in results.values()]
    return {
        "tried": len(outcomes),
        "refused": outcomes.count("refused"),
        "correct": outcomes.count("correct"),
        "hangs": outcomes.count("hang"),
        "silent": sum(o.startswith("silent") or o == "accepted" for o in outcomes),
        "wrong": sum(
            o not in GOOD_OUTCOMES
            and o != "hang"
            and not o.startswith("silent")
            and o != "accepted"
            for o in outcomes
        ),
        "max_s": max((r["seconds"] for r in results.values()), default=0.0),
        "max_mb": max((r["mb"] for r in results.values()), default=0.0),
    }


def probe_report(classes: dict[str, dict[str, Any]], code_ran: bool) -> list[str]:
    """Markdown lines: per probe class, what was tried, refused, correct, and the worst time
    and peak-memory growth of one probe; then totals and every probe that went wrong."""
    counts = {name: summarize(results) for name, results in classes.items()}
    total = {
        key: sum(c[key] for c in counts.values())
        for key in ("tried", "refused", "correct", "hangs", "silent", "wrong")
    }
    lines = [
        "## Probe classes (issue 33)",
        "",
        "Each class runs in a fresh process; every probe must be refused with its named error or",
        "behave correctly (finite outputs), within 30 s (60-90 s for runs of the CLI). *refused*:",
        "the named error; *correct*: accepted with finite results (a valid file, a bit flip that",
        "changes nothing); *s* and *+MB*: the slowest probe and the largest growth of peak RSS",
        "during one probe (CLI runs are separate processes, not counted).",
        "",
        "| class | tried | refused | correct | hangs | silent | wrong type | worst s | worst +MB |",
        "|---|---|---|---|---|---|---|---|---|",
        *(
            f"| {name} | {c['tried']} | {c['refused']} | {c['correct']} | {c['hangs']} | {c['silent']} | {c['wrong']} | {c['max_s']:.2f} | {c['max_mb']:.1f} |"
            for name, c in counts.items()
        ),
        f"| **all** | {total['tried']} | {total['refused']} | {total['correct']} | {total['hangs']} | {total['silent']} | {total['wrong']} | | |",
        "",
        f"Code executions (a module imported or a pickle run from a file): {'**yes**' if code_ran else '0'}.",
        "",
    ]
    bad = [
        (c, name, r)
        for c, results in classes.items()
        for name, r in results.items()
        if r["outcome"] not in GOOD_OUTCOMES
    ]
    lines += [f"- {c}: {name}: {r['outcome']}" for c, name, r in bad] or ["No probe went wrong."]
    memory = classes.get("resource bounds from declared settings", {})
    lines += [
        "",
        "Memory of the large valid loads (growth of peak RSS while loading and acting):",
        "",
    ]
    lines += [
        f"- {name}: +{r['mb']:.0f} MB in {r['seconds']:.2f} s"
        for name, r in memory.items()
        if name.startswith("valid BC")
    ]
    return lines + [""]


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
    classes = {
        name: run_class(name, args.work / "probes", args.quick, marker) for name in PROBE_CLASSES
    }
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
        *probe_report(classes, marker.exists()),
    ]  # fmt: skip
    args.out.write_text("\n".join(lines))
    print("\n".join(lines[:12] + probe_report(classes, marker.exists())))


if __name__ == "__main__":
    main()
