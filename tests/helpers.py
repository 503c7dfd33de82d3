"""Helpers shared by the tests (fixtures live in conftest.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces
from safetensors.torch import save_file

from sb3_decil import (
    BC,
    DeCIL,
    DiffusionPolicy,
    ImitationPolicy,
    JointBC,
    NoisyBC,
    RecurrentBC,
    StableBC,
)
from sb3_decil.algorithms import DART, MOReL
from sb3_decil.checkpoint import CHECKSUM_KEY, METADATA_KEY, metadata_checksum, read_checkpoint
from sb3_decil.data import TransitionBatch

TINY = {"hidden_dim": 16, "n_layers": 2}
"""Small networks for tests that do not need a trained policy."""

INTERSECTION_NETWORK = {"hidden_dim": 64, "n_layers": 2}
"""The authors' Intersection networks (the package default, 4x256, is sized for MetaWorld)."""
INTERSECTION_EPOCHS = 2000
"""Gradient steps on the 200 demo transitions (one batch per epoch). Measured with the
networks above (seed 0; 100 case-1 episodes from seed 10000, expert 14.98): every supervised
policy and DART 14.4-15.2 and 1.5-2.2 above a goal-only controller on 200 paired episodes,
5-23 s each; the default 6000 steps gave 13.5-15.1 at three times the cost."""

POLICY_FACTORIES: dict[str, Callable[..., ImitationPolicy]] = {
    "BC": lambda obs_space, act_space, **kw: BC(obs_space, act_space, **kw),
    "DeCIL": lambda obs_space, act_space, **kw: DeCIL(obs_space, act_space, **kw),
    "DeCIL-joint": lambda obs_space, act_space, **kw: DeCIL(
        obs_space, act_space, variant="joint", **kw
    ),
    # recurrent through predict's state: the harness's episodes pass it back
    "DeCIL-adaptive": lambda obs_space, act_space, **kw: DeCIL(
        obs_space, act_space, inference="adaptive_filter", **kw
    ),
    "DiffusionPolicy": lambda obs_space, act_space, **kw: DiffusionPolicy(
        obs_space, act_space, **kw
    ),
    "NoisyBC": lambda obs_space, act_space, **kw: NoisyBC(obs_space, act_space, **kw),
    # recurrent through predict's state (its window of observations)
    "RecurrentBC": lambda obs_space, act_space, **kw: RecurrentBC(obs_space, act_space, **kw),
    "JointBC": lambda obs_space, act_space, **kw: JointBC(obs_space, act_space, **kw),
    "StableBC": lambda obs_space, act_space, **kw: StableBC(
        obs_space, act_space, controlled_dims=[0, 1], **kw
    ),
    # learn_from_demos alone is DART's iteration 0, BC on the demos (a 2x64 learner keeps the
    # harness cheap; the expert loop is tested in tests/algorithms/test_dart.py)
    "DART": lambda obs_space, act_space, **kw: DART(
        obs_space, act_space, **{"hidden_dim": 64, "n_layers": 2, **kw}
    ),
    # one PPO update (2048 steps) keeps the harness cheap; the default budget is tested in
    # tests/algorithms/test_morel.py
    "MOReL": lambda obs_space, act_space, **kw: MOReL(obs_space, act_space, rl_steps=2048, **kw),
}
"""Every policy the shared harness runs; later methods add themselves here."""
RECURRENT_POLICIES = ("DeCIL-adaptive", "RecurrentBC")
"""Those of POLICY_FACTORIES whose ``predict`` returns a state to pass back."""

DISCRETE_POLICIES = ("BC", "DeCIL", "DeCIL-adaptive", "NoisyBC")
"""Those of POLICY_FACTORIES that take Discrete action spaces (tests/policies/test_discrete.py
runs them on CartPole)."""

SUPERVISED_POLICIES = (
    "BC",
    "DeCIL",
    "DeCIL-joint",
    "DiffusionPolicy",
    "JointBC",
    "NoisyBC",
    "StableBC",
)
"""The supervised policies (one loss on transitions; not DART or MOReL)."""


def box_space(dim: int) -> spaces.Box:
    """An unbounded float32 Box of shape (dim,)."""
    return spaces.Box(-np.inf, np.inf, (dim,), np.float32)


def random_batch(obs_dim: int = 4, act_dim: int = 2, n: int = 64, seed: int = 0) -> TransitionBatch:
    """Standard-normal transitions, as if already normalized."""
    g = torch.Generator().manual_seed(seed)
    return TransitionBatch(
        obs=torch.randn(n, obs_dim, generator=g),
        act=torch.randn(n, act_dim, generator=g),
        next_obs=torch.randn(n, obs_dim, generator=g),
    )


REPOSITORY = Path(__file__).resolve().parents[1]


def run_module(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """``python -m <args>`` from the repository root; fails the test with its stderr unless it
    exits 0."""
    done = subprocess.run(
        [sys.executable, "-m", *args], cwd=REPOSITORY, capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return done


ROUNDING = {"rtol": 1e-5, "atol": 1e-6}
"""How far two float32 trainings that differ only in the BLAS kernels' summation order (one
batched model vs each run alone) may drift in a few steps: bit-identical where mm and bmm sum
alike (the Intel machines these tests were first run on), ~1e-8 apart on an AMD EPYC (AVX2);
a wrong seed, batch order or loss is off by ~1e-1."""


def assert_same_training(a: torch.nn.Module, b: torch.nn.Module, exact: bool = False) -> None:
    """Every tensor of ``a``'s state dict equals ``b``'s up to :data:`ROUNDING` (bit for bit
    with ``exact``)."""
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        if x.dtype.is_floating_point and not exact:
            torch.testing.assert_close(x, y, **ROUNDING, msg=name)
        else:
            assert torch.equal(x, y), name


def assert_same_logs(a: list[dict[str, float]], b: list[dict[str, float]]) -> None:
    """Two training logs (or histories) with the same entries and keys, values equal up to
    :data:`ROUNDING`."""
    assert len(a) == len(b)
    for entry_a, entry_b in zip(a, b, strict=True):
        assert entry_a.keys() == entry_b.keys()
        for key, value in entry_a.items():
            assert entry_b[key] == pytest.approx(
                value, rel=ROUNDING["rtol"], abs=ROUNDING["atol"]
            ), key


def markdown_table(text: str, after: str | None = None) -> dict[str, list[str]]:
    """The first Markdown table of ``text`` (after the first line equal to ``after``, when
    given) as first column -> the row's other cells, stripped."""
    lines = text.splitlines()
    if after is not None:
        lines = lines[lines.index(after) + 1 :]
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows: dict[str, list[str]] = {}
    for line in lines[start + 2 :]:  # past the header and its |---| line
        if not line.startswith("|"):
            break
        name, *cells = (cell.strip() for cell in line.strip().strip("|").split("|"))
        rows[name] = cells
    return rows


def mean_and_std(values: list[float]) -> str:
    """``"m ± s"`` with 2 decimals (s: the sample std, ddof 1), or ``"m"`` for one value: the
    reports' entries, recomputed with the standard library."""
    import statistics

    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.fmean(values):.2f} ± {statistics.stdev(values):.2f}"


@dataclass
class FakeTrajectory:
    """imitation's Trajectory / TrajectoryWithRew, as duck-typed by Demos.from_imitation."""

    obs: np.ndarray
    acts: np.ndarray
    infos: object = None
    terminal: bool = True
    rews: np.ndarray | None = None


@dataclass
class FakeTransitions:
    """imitation's Transitions, as duck-typed by Demos.from_imitation."""

    obs: np.ndarray
    acts: np.ndarray
    next_obs: np.ndarray
    dones: np.ndarray
    infos: object = None


def rewrite_header(source, target, reseal=True, **changes) -> None:
    """Copy a checkpoint with its sb3_decil metadata changed (None deletes a key); its metadata
    checksum recomputed (``reseal``), so that only the intended defect remains."""
    tensors, header = read_checkpoint(source)
    for key, value in changes.items():
        if value is None:
            header.pop(key)
        else:
            header[key] = value
    if reseal and CHECKSUM_KEY not in changes:
        header[CHECKSUM_KEY] = metadata_checksum(header)
    save_file(tensors, str(target), metadata={METADATA_KEY: json.dumps(header)})
