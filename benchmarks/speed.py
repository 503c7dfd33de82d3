"""Speed and scale (issue 16): ours vs hand-written floors, measured side by side in one run.

Rows: BC and DeCIL epoch time vs a hand-written PyTorch loop on the same data; ``predict`` of
one observation vs the raw MLP forward of the same weights; DeCIL batch of 8 vs one; every other
policy's ``predict``; ``export_onnx`` and a deployment process's start-up; an Adam step on
subnormal statistics with and without flushing; the policy's share of MetaWorld evaluation wall
time with 1 and 10 envs;
peak RSS of a DeCIL training; K runs trained as one batched model (``sb3_decil.trainer.learn_many``) vs
one after another, on Intersection (tiny nets) and on 4000 MetaWorld transitions; imitation's
BC when ``imitation`` imports. One torch thread; repeats interleaved, medians reported, every
ratio against a baseline timed in the same run.

    python -m benchmarks.speed           # writes benchmarks/results/speed.md (a few minutes)
    python -m benchmarks.speed --quick   # fewer repeats and epochs; writes only to --out
    python -m benchmarks.speed --only deploy   # the OnnxPolicy rows alone; writes only to --out
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from benchmarks.common import DATA_DIR, RESULTS, machine_line, publish, single_thread
from benchmarks.report import md_head, md_row
from benchmarks.reproduce import reproduction_rows

TASK = "drawer-close-v3"
N_TRANSITIONS = 4000  # the paper's 8 train demos x 500 steps
BATCH = 1024
SETUP_TRANSITIONS = 50_000
TINY = {"hidden_dim": 32, "n_layers": 2}  # "tiny" Intersection nets for the K-run rows


# ------------------------------------------------------------------ timing
def median_times(fns: dict[str, Callable[[], Any]], repeats: int, number: int) -> dict[str, float]:
    """CPU seconds per call of each function: ``repeats`` blocks of ``number`` calls, the
    functions interleaved block by block (so load drifts hit all alike), median block. The
    clock is this thread's CPU time (every timed function runs on one thread), so time spent
    waiting for a core of a shared machine is not counted."""
    for fn in fns.values():
        fn()  # warm-up
    blocks: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.thread_time()
            for _ in range(number):
                fn()
            blocks[name].append((time.thread_time() - start) / number)
    return {name: float(np.median(times)) for name, times in blocks.items()}


# ------------------------------------------------------------------ data
def metaworld_demos(n: int = N_TRANSITIONS) -> Any:
    """``n`` drawer-close transitions: the cached scripted-expert demos (collected when absent),
    rows repeated up to ``n`` (timing depends on the sizes, not on the values)."""
    from sb3_decil import Demos
    from sb3_decil.envs.metaworld import collect_metaworld_demos

    demos = collect_metaworld_demos(TASK, n_episodes=3, seed=0, data_dir=DATA_DIR)
    rows = np.arange(n) % len(demos)
    return Demos.from_arrays(
        demos.observations[rows], demos.actions[rows], demos.next_observations[rows]
    )


def metaworld_spaces() -> tuple[Any, Any]:
    from sb3_decil.envs.metaworld import make_metaworld_env

    env = make_metaworld_env(TASK)
    spaces = (env.observation_space, env.action_space)
    env.close()
    return spaces


def intersection_runs(k: int) -> tuple[list[Any], Any, Any]:
    """K Intersection demo sets of 10 episodes (200 transitions each) and the env's spaces."""
    import gymnasium as gym

    from sb3_decil import Demos, IntersectionExpert
    from sb3_decil.envs import INTERSECTION_ID

    env = gym.make(INTERSECTION_ID)
    demos = [Demos.collect(env, IntersectionExpert(), 10, seed=1_000 + s) for s in range(k)]
    spaces = (env.observation_space, env.action_space)
    env.close()
    return demos, *spaces


# ------------------------------------------------------------------ hand-written floors
class HandMLP(nn.Module):
    """The paper's MLP written out (4 ReLU layers of 256 summed, tanh, linear head), for the
    floors."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        hidden = 256
        widths = [in_dim] + [hidden] * 4
        self.layers = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:], strict=True)
        )
        self.head = nn.Linear(hidden, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        total = 0
        for layer in self.layers:
            x = torch.relu(layer(x))
            total = total + x
        return self.head(torch.tanh(total))


def raw_forward(mlp: Any, x: torch.Tensor) -> torch.Tensor:
    """A SkipSumMLP's forward as bare ``F.linear`` calls on its weights (no module calls)."""
    total = 0
    for layer in mlp.hidden:
        x = torch.relu(F.linear(x, layer.weight, layer.bias))
        total = total + x
    return F.linear(torch.tanh(total), mlp.head.weight, mlp.head.bias)


def hand_loop(demos: Any, decil: bool) -> Callable[[], None]:
    """One epoch of a hand-written PyTorch loop (data normalized once, randperm batches, Adam;
    torch seeded with 0): BC, or DeCIL's pair f(x) -> x' and d([x, x' + noise]) -> [a, x']."""
    torch.manual_seed(0)
    mean, std = demos.observations.mean(0), demos.observations.std(0) + 1e-2
    obs = torch.as_tensor((demos.observations - mean) / std, dtype=torch.float32)
    nxt = torch.as_tensor((demos.next_observations - mean) / std, dtype=torch.float32)
    act = torch.as_tensor(demos.actions, dtype=torch.float32)
    d_obs, d_act = obs.shape[1], act.shape[1]
    if decil:
        nets = [HandMLP(d_obs, d_obs), HandMLP(2 * d_obs, d_act + d_obs)]
    else:
        nets = [HandMLP(d_obs, d_act)]
    params = [p for net in nets for p in net.parameters()]
    optimizer = torch.optim.Adam(params, lr=1e-3)
    generator = torch.Generator().manual_seed(0)
    n = len(obs)

    def epoch() -> None:
        order = torch.randperm(n, generator=generator)
        for start in range(0, n, BATCH):
            rows = order[start : start + BATCH]
            x, a, y = obs[rows], act[rows], nxt[rows]
            if decil:
                noisy = y + 0.2 * torch.randn(y.shape, generator=generator)
                loss = F.mse_loss(nets[0](x), y) + F.mse_loss(
                    nets[1](torch.cat([x, noisy], 1)), torch.cat([a, y], 1)
                )
            else:
                loss = F.mse_loss(nets[0](x), a)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

    return epoch


def imitation_bc_epoch(demos: Any, spaces: tuple[Any, Any]) -> Callable[[], None] | None:
    """One epoch of imitation's ``bc.BC`` (its default policy) on the demos, or None when
    ``imitation`` is not installed."""
    if importlib.util.find_spec("imitation") is None:
        return None
    from imitation.algorithms import bc
    from imitation.data.types import Transitions

    transitions = Transitions(
        obs=demos.observations,
        acts=demos.actions,
        infos=np.array([{}] * len(demos)),
        next_obs=demos.next_observations,
        dones=np.zeros(len(demos), bool),
    )
    trainer = bc.BC(
        observation_space=spaces[0],
        action_space=spaces[1],
        demonstrations=transitions,
        rng=np.random.default_rng(0),
        batch_size=BATCH,
    )
    return lambda: trainer.train(n_epochs=1, progress_bar=False)


# ------------------------------------------------------------------ rows
def training_rows(demos: Any, spaces: tuple[Any, Any], repeats: int, epochs: int) -> list[dict]:
    from sb3_decil import BC, DeCIL

    bc = BC(*spaces, seed=0)
    decil = DeCIL(*spaces, seed=0)
    fns = {
        "BC": lambda: bc.learn_from_demos(demos, n_epochs=epochs, batch_size=BATCH),
        "DeCIL": lambda: decil.learn_from_demos(demos, n_epochs=epochs, batch_size=BATCH),
        "hand BC": _epochs(hand_loop(demos, decil=False), epochs),
        "hand DeCIL": _epochs(hand_loop(demos, decil=True), epochs),
    }
    imitation = imitation_bc_epoch(demos, spaces)
    if imitation is not None:
        fns["imitation BC"] = _epochs(imitation, epochs)
    t = {k: v / epochs for k, v in median_times(fns, repeats, 1).items()}
    rows = [
        _row("BC epoch", t["BC"], "hand-written PyTorch loop", t["hand BC"], 1.1),
        _row("DeCIL epoch (f + d)", t["DeCIL"], "hand-written pair", t["hand DeCIL"], 1.1),
    ]
    if imitation is not None:
        rows.append(
            _row("imitation's BC epoch", t["imitation BC"], "hand-written loop", t["hand BC"], None)
        )
    return rows


def _epochs(epoch: Callable[[], None], n: int) -> Callable[[], None]:
    def run() -> None:
        for _ in range(n):
            epoch()

    return run


def predict_rows(demos: Any, spaces: tuple[Any, Any], repeats: int, number: int) -> list[dict]:
    from sb3_decil import BC, DeCIL, DiffusionPolicy, JointBC, NoisyBC, StableBC

    policies = {
        "BC": BC(*spaces, seed=0),
        "DeCIL": DeCIL(*spaces, seed=0),
        "DeCIL filter": DeCIL(*spaces, seed=0, inference="filter"),
        "DeCIL adaptive_filter": DeCIL(*spaces, seed=0, inference="adaptive_filter"),
        "NoisyBC": NoisyBC(*spaces, seed=0),
        "JointBC": JointBC(*spaces, seed=0),
        "StableBC": StableBC(*spaces, seed=0, controlled_dims=(0, 1, 2, 3), penalty_rows=8),
        "DiffusionPolicy": DiffusionPolicy(*spaces, seed=0),
    }
    for policy in policies.values():
        policy.learn_from_demos(demos, n_epochs=1, batch_size=BATCH)
    obs = demos.observations[0].astype(np.float64)  # what a MetaWorld env returns
    obs8 = demos.observations[:8].astype(np.float64)
    x = torch.as_tensor(obs[None], dtype=torch.float32)
    bc, decil = policies["BC"], policies["DeCIL"]

    def raw_bc() -> Any:
        with torch.inference_mode():
            return raw_forward(bc.actor, x)

    def raw_decil() -> Any:
        with torch.inference_mode():
            return raw_forward(decil.denoiser, torch.cat([x, raw_forward(decil.dynamics, x)], 1))

    def raw_three_passes() -> Any:
        # the adaptive filter's networks alone: d on (x_hat_{t-1}, o_t), then f and d at x_hat_t
        with torch.inference_mode():
            estimate = raw_forward(decil.denoiser, torch.cat([x, x], 1))[:, decil.act_dim :]
            return raw_forward(
                decil.denoiser, torch.cat([estimate, raw_forward(decil.dynamics, estimate)], 1)
            )

    low, high = bc.action_space.low, bc.action_space.high

    def flat_bc() -> Any:
        # predict's work written out with none of its layers: the cast and finiteness check,
        # the normalizers' ops, the MLP, the output check and the clip
        batch = obs.reshape(1, -1).astype(np.float32)
        if not np.isfinite(batch).all():
            raise ValueError
        with torch.inference_mode():
            z = bc.obs_normalizer.forward(torch.from_numpy(batch))
            actions = bc.action_normalizer.unnormalize(bc.actor.forward(z)).numpy()
        if not np.isfinite(actions).all():
            raise ValueError
        return np.minimum(np.maximum(actions, low), high)[0]

    if not np.array_equal(flat_bc(), bc.predict(obs, deterministic=True)[0]):
        raise AssertionError("the flat floor must compute BC.predict's actions")
    states: dict[str, Any] = {}

    def filter_step(name: str) -> None:
        _, states[name] = policies[name].predict(obs, state=states.get(name), deterministic=True)

    z = torch.zeros(1, bc.act_dim)  # a normalized action

    def normalizers() -> Any:
        with torch.inference_mode():
            return bc.obs_normalizer(x), bc.action_normalizer.unnormalize(z)

    fns: dict[str, Callable[[], Any]] = {
        "raw BC": raw_bc,
        "BC input checks": lambda: bc._check_observation(obs),
        "BC normalizers": normalizers,
        "raw DeCIL": raw_decil,
        "raw DeCIL three passes": raw_three_passes,
        "flat BC": flat_bc,
        "DeCIL batch 8": lambda: decil.predict(obs8, deterministic=True),
    }
    for name, policy in policies.items():
        if name.startswith("DeCIL "):
            fns[name] = lambda name=name: filter_step(name)
        else:
            fns[name] = lambda policy=policy: policy.predict(obs, deterministic=True)
    t = median_times(fns, repeats, number)
    rows = [
        _row("BC predict, one obs", t["BC"], "raw MLP forward", t["raw BC"], 1.5),
        _row("DeCIL predict (one_step), one obs", t["DeCIL"], "raw f then d", t["raw DeCIL"], 1.5),
        _row("DeCIL predict, batch of 8", t["DeCIL batch 8"], "one obs", t["DeCIL"], 1.2),
        _row(
            "DeCIL predict (adaptive_filter), one obs, along an episode",
            t["DeCIL adaptive_filter"],
            "one_step",
            t["DeCIL"],
            1.6,
        ),
        _row(
            "adaptive_filter's three network passes alone (raw d, then f and d)",
            t["raw DeCIL three passes"],
            "raw f then d",
            t["raw DeCIL"],
            None,
        ),
        _row(
            "DeCIL predict (filter), one obs, along an episode",
            t["DeCIL filter"],
            "one_step",
            t["DeCIL"],
            None,
        ),
        _row(
            "BC predict, one obs",
            t["BC"],
            "the same work written flat (cast, checks, normalizer ops, MLP, clip)",
            t["flat BC"],
            None,
        ),
        *_breakdown_rows(t),
    ]
    for name in ("NoisyBC", "JointBC", "StableBC", "DiffusionPolicy"):
        rows.append(_row(f"{name} predict, one obs", t[name], "BC predict", t["BC"], None))
    return rows


def numpy_predict(policy: Any) -> Callable[[np.ndarray], np.ndarray]:
    """A BC policy's ``predict`` on one observation as bare float32 NumPy math on its weights
    (normalize, the MLP, un-normalize, clip; no input checks): the floor of a torch-free
    deployment."""

    def array(tensor: torch.Tensor) -> np.ndarray:
        return tensor.detach().cpu().numpy()

    layers = [(array(layer.weight).T.copy(), array(layer.bias)) for layer in policy.actor.hidden]
    head = (array(policy.actor.head.weight).T.copy(), array(policy.actor.head.bias))
    obs_norm, act_norm = policy.obs_normalizer, policy.action_normalizer
    mean, scale = array(obs_norm.mean), array(obs_norm.scale)
    act_mean, act_scale = array(act_norm.mean), array(act_norm.scale)
    low, high = policy.action_space.low, policy.action_space.high

    def predict(obs: np.ndarray) -> np.ndarray:
        x = (obs.astype(np.float32) - mean) / scale
        total = 0.0
        for weight, bias in layers:
            x = np.maximum(x @ weight + bias, 0.0)
            total = total + x
        action = (np.tanh(total) @ head[0] + head[1]) * act_scale + act_mean
        return np.minimum(np.maximum(action, low), high)

    return predict


def deploy_rows(demos: Any, spaces: tuple[Any, Any], repeats: int, number: int) -> list[dict]:
    """``OnnxPolicy.predict`` of an exported BC, one observation, against the same math in
    NumPy (and BC's own ``predict`` against it); none without onnxruntime."""
    if importlib.util.find_spec("onnxruntime") is None:
        return []
    import tempfile

    from sb3_decil import BC
    from sb3_decil.deploy import OnnxPolicy

    bc = BC(*spaces, seed=0)
    bc.learn_from_demos(demos, n_epochs=1, batch_size=BATCH)
    obs = demos.observations[0].astype(np.float64)  # what a MetaWorld env returns
    with tempfile.TemporaryDirectory() as folder:
        bc.export_onnx(Path(folder) / "bc.onnx")
        deployed = OnnxPolicy(Path(folder) / "bc.onnx")
    floor = numpy_predict(bc)
    native = bc.predict(obs, deterministic=True)[0]
    for actions in (floor(obs), deployed.predict(obs)[0]):
        assert np.allclose(actions, native, atol=1e-5), "the timed functions disagree"
    t = median_times(
        {
            "numpy": lambda: floor(obs),
            "onnx": lambda: deployed.predict(obs),
            "BC": lambda: bc.predict(obs, deterministic=True),
        },
        repeats,
        number,
    )
    return [
        _row(
            "OnnxPolicy predict (BC), one obs", t["onnx"], "the same math in NumPy", t["numpy"], 2.0
        ),
        _row("BC predict (torch), one obs", t["BC"], "the same math in NumPy", t["numpy"], None),
    ]


def export_rows(demos: Any, spaces: tuple[Any, Any], repeats: int) -> list[dict]:
    """``export_onnx`` of a trained BC and DeCIL (4x256 nets) against ``save`` of the same
    policy, and a fresh process's first export (it imports torch's exporter) against its
    second (``--export-child``); none without onnx."""
    if importlib.util.find_spec("onnx") is None:
        return []
    import tempfile

    from sb3_decil import BC, DeCIL

    rows = []
    for cls in (BC, DeCIL):
        policy = cls(*spaces, seed=0)
        policy.learn_from_demos(demos, n_epochs=1, batch_size=BATCH)
        with tempfile.TemporaryDirectory() as folder:
            t = median_times(
                {
                    "export": lambda p=policy: p.export_onnx(Path(folder) / "p.onnx"),
                    "save": lambda p=policy: p.save(Path(folder) / "p.safetensors"),
                },
                max(1, repeats // 3),
                1,
            )
        rows.append(_row(f"{cls.__name__} export_onnx", t["export"], "save", t["save"], None))
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.speed", "--export-child"],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parent.parent,
    )
    first, second = map(float, done.stdout.split()[-2:])
    rows.append(_row("BC export_onnx, a fresh process's first", first, "its second", second, None))
    return rows


def export_child() -> None:
    """Print the CPU time of this process's first and second ``export_onnx`` of a BC trained
    for one epoch."""
    import tempfile

    from sb3_decil import BC

    single_thread()
    policy = BC(*metaworld_spaces(), seed=0)
    policy.learn_from_demos(metaworld_demos(), n_epochs=1, batch_size=BATCH)
    times = []
    with tempfile.TemporaryDirectory() as folder:
        for name in ("first", "second"):
            start = time.thread_time()
            policy.export_onnx(Path(folder) / f"{name}.onnx")
            times.append(time.thread_time() - start)
    print(*times)


STARTUP_IMPORTS = {
    "deploy": "import sb3_decil.deploy, onnxruntime",
    "floor": "import numpy, gymnasium, onnxruntime",
}
"""What a deployment process imports (:mod:`sb3_decil.deploy`, which imports torch through
the package where torch is installed), and what it needs without torch."""


STARTUP_MEASURE = (  # imports nothing else: VmHWM read by hand (Linux)
    "import time; start = time.process_time(); {}; seconds = time.process_time() - start; "
    "status = open('/proc/self/status').read(); "
    "print(seconds, status.split('VmHWM:')[1].split()[0])"
)
"""A fresh process's script: run a statement, print its CPU seconds and the peak RSS in KiB."""


def startup_rows(repeats: int) -> list[dict]:
    """CPU time and peak RSS of a fresh process importing :mod:`sb3_decil.deploy`, against one
    importing only numpy, gymnasium and onnxruntime (medians of ``repeats`` processes); none
    without onnxruntime."""
    if importlib.util.find_spec("onnxruntime") is None:
        return []
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in STARTUP_IMPORTS}
    for _ in range(repeats):
        for name, statement in STARTUP_IMPORTS.items():
            done = subprocess.run(
                [sys.executable, "-c", STARTUP_MEASURE.format(statement)],
                capture_output=True,
                text=True,
                check=True,
                cwd=Path(__file__).resolve().parent.parent,
            )
            seconds, kib = done.stdout.split()[-2:]
            samples[name].append((float(seconds), int(kib) / 1024))
    cpu = {name: float(np.median([s for s, _ in got])) for name, got in samples.items()}
    rss = {name: float(np.median([m for _, m in got])) for name, got in samples.items()}
    return [
        _row(
            "start-up: import sb3_decil.deploy and onnxruntime (torch installed), CPU time",
            cpu["deploy"],
            "import numpy, gymnasium, onnxruntime",
            cpu["floor"],
            None,
        ),
        {
            "what": "start-up: import sb3_decil.deploy and onnxruntime (torch installed), peak RSS",
            "ours": f"{rss['deploy']:.0f} MiB",
            "floor": f"import numpy, gymnasium, onnxruntime {rss['floor']:.0f} MiB",
            "ratio": f"+{rss['deploy'] - rss['floor']:.0f} MiB",
            "goal": "reported",
        },
    ]


def subnormal_adam_step(spaces: tuple[Any, Any]) -> Callable[[bool], torch.optim.Adam]:
    """``step(flush)``: one Adam step of a 4x256 BC network whose moment estimates are set to
    subnormal floats first (what late training leaves on weights whose gradients vanish), with
    subnormals flushed to zero (what training does, :func:`sb3_decil.training.flush_denormal`)
    or not; returns the optimizer."""
    from sb3_decil.nn import SkipSumMLP

    net = SkipSumMLP(spaces[0].shape[0], spaces[1].shape[0], 256, 4)
    optimizer = torch.optim.Adam(net.parameters(), lr=4e-4)  # weight decay: no zero gradients
    for parameter in net.parameters():
        parameter.grad = torch.zeros_like(parameter)
    optimizer.step()  # creates the moment estimates

    def step(flush: bool) -> torch.optim.Adam:
        torch.set_flush_denormal(flush)
        try:
            for state in optimizer.state.values():
                state["exp_avg"].fill_(1e-39)  # below float32's smallest normal, 1.2e-38
                state["exp_avg_sq"].fill_(1e-39)
            optimizer.step()
        finally:
            torch.set_flush_denormal(False)
        return optimizer

    return step


def subnormal_adam_rows(spaces: tuple[Any, Any], repeats: int, number: int) -> list[dict]:
    """:func:`subnormal_adam_step` with subnormals kept against flushed."""
    step = subnormal_adam_step(spaces)
    t = median_times(
        {"kept": lambda: step(False), "flushed": lambda: step(True)}, repeats, number // 10
    )
    return [
        _row(
            "Adam step on subnormal moment estimates (4x256 net), subnormals kept",
            t["kept"],
            "flushed to zero (what training does)",
            t["flushed"],
            None,
        )
    ]


def setup_rows(spaces: tuple[Any, Any], repeats: int) -> list[dict]:
    """The set-up of ``learn_from_demos`` on 50k transitions: the normalizer statistics and the
    batch preparation (``to_batch``, ``_prepare``) of BC and DeCIL, and the check of the demos
    that precedes them (``Demos.checked``)."""
    from sb3_decil import BC, DeCIL

    demos = metaworld_demos(SETUP_TRANSITIONS)
    policies = {"BC": BC(*spaces, seed=0), "DeCIL": DeCIL(*spaces, seed=0)}

    def setup(policy: Any) -> None:
        policy.fit_normalizers(demos)
        policy._prepare(policy.to_batch(demos))

    fns: dict[str, Callable[[], Any]] = {
        name: lambda policy=policy: setup(policy) for name, policy in policies.items()
    }
    fns["check"] = demos.checked
    t = median_times(fns, repeats, 1)
    rows = [
        {
            "what": f"set-up of {name}'s learn_from_demos on {SETUP_TRANSITIONS // 1000}k "
            "transitions (normalizer statistics, batch preparation)",
            "ours": _fmt(t[name]),
            "floor": "–",
            "ratio": "–",
            "goal": f"<= 10 ms ({'met' if t[name] <= 0.01 else 'not met'})",
        }
        for name in policies
    ]
    rows.append(
        {
            "what": f"the demos' check before it (Demos.checked), {SETUP_TRANSITIONS // 1000}k "
            "transitions",
            "ours": _fmt(t["check"]),
            "floor": "–",
            "ratio": "–",
            "goal": "–",
        }
    )
    return rows


def fused_rows(demos: Any, spaces: tuple[Any, Any], repeats: int) -> list[dict]:
    """BC training at batch 32 with ``optimizer_kwargs={"fused": True}`` against the default
    Adam."""
    from sb3_decil import BC

    settings = {"gradient_steps": 200, "batch_size": 32}
    fns = {
        name: lambda kwargs=kwargs: BC(*spaces, seed=0, optimizer_kwargs=kwargs).learn_from_demos(
            demos, **settings
        )
        for name, kwargs in (("default", None), ("fused", {"fused": True}))
    }
    t = {k: v / settings["gradient_steps"] for k, v in median_times(fns, repeats, 1).items()}
    return [
        _row(
            "BC gradient step at batch 32, optimizer_kwargs={'fused': True}",
            t["fused"],
            "default Adam",
            t["default"],
            None,
        )
    ]


def _breakdown_rows(t: dict[str, float]) -> list[dict]:
    """Where BC predict's time beyond the raw forward goes: its input checks (dtype, shape,
    float32 cast, finiteness), the two normalizers, and the rest (``inference_mode``, numpy <->
    torch, the clip to the action bounds, module calls), each as a share of the raw forward."""
    rest = t["BC"] - t["raw BC"] - t["BC input checks"] - t["BC normalizers"]
    parts = (
        ("input checks", t["BC input checks"]),
        ("normalize + unnormalize", t["BC normalizers"]),
        ("the rest (inference_mode, numpy <-> torch, clip, module calls)", rest),
    )
    return [
        _row(f"BC predict overhead: {what}", seconds, "raw MLP forward", t["raw BC"], None)
        for what, seconds in parts
    ]


def evaluation_rows(demos: Any, spaces: tuple[Any, Any], quick: bool) -> list[dict]:
    """The policy's share of ``evaluate`` wall time (BC on drawer-close, 500-step episodes)."""
    from sb3_decil import BC
    from sb3_decil.envs.metaworld import make_metaworld_env
    from sb3_decil.evaluation import evaluate

    policy = BC(*spaces, seed=0)
    policy.learn_from_demos(demos, n_epochs=1, batch_size=BATCH)
    predict = policy.predict
    spent = [0.0]

    def timed(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return predict(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - start

    policy.predict = timed
    rows = []
    for n_envs in (1, 10):
        spent[0] = 0.0
        start = time.perf_counter()
        evaluate(
            policy, lambda: make_metaworld_env(TASK), n_envs if quick else 2 * n_envs, 0, n_envs
        )
        wall = time.perf_counter() - start
        share = spent[0] / wall
        rows.append(
            {
                "what": f"policy share of MetaWorld evaluation wall time, {n_envs} env(s)",
                "ours": f"{100 * share:.0f}% ({wall:.1f} s wall)",
                "floor": "–",
                "ratio": "–",
                "goal": f"<= 20% ({'met' if share <= 0.2 else 'not met'})",
            }
        )
    return rows


def rss_rows(quick: bool) -> list[dict]:
    """Peak RSS of a fresh process that imports everything, of one that also trains DeCIL on
    the 4000 transitions, and of one that does what a MetaWorld study cell does (that
    training, then evaluation on 10 envs at two noise levels) (``--rss-child``)."""
    peaks = {}
    for what in RSS_CHILDREN:
        done = subprocess.run(
            [sys.executable, "-m", "benchmarks.speed", "--rss-child", what]
            + (["--quick"] if quick else []),
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parent.parent,
        )
        peaks[what] = int(done.stdout.split()[-1]) / 1024  # KiB
    return [
        {
            "what": "peak RSS of a MetaWorld DeCIL training (4000 transitions)",
            "ours": f"{peaks['train']:.0f} MiB",
            "floor": f"imports alone {peaks['import']:.0f} MiB",
            "ratio": f"+{peaks['train'] - peaks['import']:.1f} MiB",
            "goal": "reported",
        },
        {
            "what": "peak RSS of a MetaWorld study cell's process (that training, then "
            "evaluation on 10 envs)",
            "ours": f"{peaks['cell']:.0f} MiB",
            "floor": f"imports alone {peaks['import']:.0f} MiB",
            "ratio": f"+{peaks['cell'] - peaks['import']:.1f} MiB",
            "goal": "reported (a study on N workers: N such processes and a driver)",
        },
    ]


RSS_CHILDREN = ("import", "train", "cell")


def rss_child(what: str, quick: bool) -> None:
    import functools

    from sb3_decil import DeCIL
    from sb3_decil.envs.metaworld import make_metaworld_env
    from sb3_decil.evaluation import evaluate_under_noise

    single_thread()
    demos = metaworld_demos()
    spaces = metaworld_spaces()
    if what in ("train", "cell"):
        policy = DeCIL(*spaces, seed=0)
        policy.learn_from_demos(demos, n_epochs=2 if quick else 20)
    if what == "cell":
        env = functools.partial(make_metaworld_env, TASK)
        evaluate_under_noise(policy, env, (0.0, 1e-2), n_episodes=10, n_envs=10)
    print(peak_rss_kib())


def peak_rss_kib() -> int:
    """This process's peak resident set in KiB: ``VmHWM`` of ``/proc/self/status`` where it
    exists. ``ru_maxrss`` (the fallback) is no use for a child on Linux: it keeps the high-water
    mark of the forked copy of its parent from before ``exec``."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def batched_rows(
    name: str,
    runs: list[Any],
    spaces: tuple[Any, Any],
    settings: dict,
    epochs: int,
    repeats: int,
    classes: tuple[str, ...] = ("BC", "DeCIL"),
) -> list[dict]:
    """K runs one after another (``learn_from_demos``) vs as one model (``learn_many``), for
    each policy class named in ``classes``."""
    from sb3_decil.policies import policy_class
    from sb3_decil.trainer import learn_many

    rows = []
    k = len(runs)
    for cls in map(policy_class, classes):

        def alone(cls: type = cls) -> None:
            for seed, demos in enumerate(runs):
                cls(*spaces, seed=seed, **settings).learn_from_demos(
                    demos, n_epochs=epochs, batch_size=BATCH
                )

        def together(cls: type = cls) -> None:
            policies = [cls(*spaces, seed=seed, **settings) for seed in range(k)]
            learn_many(policies, runs, n_epochs=epochs, batch_size=BATCH)

        t = median_times({"alone": alone, "together": together}, repeats, 1)
        rows.append(
            {
                "what": f"{k} {cls.__name__} runs, {name}, {epochs} epochs",
                "ours": f"{t['together']:.2f} s as one batched model",
                "floor": f"{t['alone']:.2f} s one after another",
                "ratio": f"{t['together'] / t['alone']:.2f} (speed-up {t['alone'] / t['together']:.1f}x)",
                "goal": "> 1x speed-up"
                + (" (met)" if t["together"] < t["alone"] else " (not met)"),
            }
        )
    return rows


def dart_rows(k: int, spaces: tuple[Any, Any], epochs: int) -> list[dict]:
    """K DART runs (BC learner, 2x32 nets) on Intersection, 1 demo then 2 rounds of 2 noisy
    expert episodes, one after another vs in lockstep (``learn_many_from_expert``)."""
    import gymnasium as gym

    from sb3_decil import IntersectionExpert
    from sb3_decil.algorithms import DART
    from sb3_decil.algorithms.dart import learn_many_from_demos, learn_many_from_expert
    from sb3_decil.envs import INTERSECTION_ID

    initial, _, _ = intersection_runs(k)
    initial = [demos.select_episodes(range(1)) for demos in initial]
    rounds = {"n_iterations": 2, "episodes_per_iteration": 2, "n_epochs": epochs}

    def make_env(seed: int) -> Any:
        return gym.make(INTERSECTION_ID)

    def alone() -> None:
        for seed, demos in enumerate(initial):
            dart = DART(*spaces, seed=seed, **TINY)
            dart.learn_from_demos(demos, n_epochs=epochs)
            dart.learn_from_expert(make_env, IntersectionExpert(), **rounds)

    def together() -> None:
        darts = [DART(*spaces, seed=seed, **TINY) for seed in range(k)]
        learn_many_from_demos(darts, initial, n_epochs=epochs)
        learn_many_from_expert(darts, make_env, [IntersectionExpert() for _ in darts], **rounds)

    t = median_times({"alone": alone, "together": together}, 1, 1)
    return [
        {
            "what": f"{k} DART runs (BC learner), Intersection 1 demo + 2 rounds of 2 episodes, "
            f"2x32 nets, {epochs} epochs per round",
            "ours": f"{t['together']:.2f} s in lockstep",
            "floor": f"{t['alone']:.2f} s one after another",
            "ratio": f"{t['together'] / t['alone']:.2f} (speed-up {t['alone'] / t['together']:.1f}x)",
            "goal": "> 1x speed-up" + (" (met)" if t["together"] < t["alone"] else " (not met)"),
        }
    ]


def _row(what: str, ours: float, floor_name: str, floor: float, goal: float | None) -> dict:
    ratio = ours / floor
    return {
        "what": what,
        "ours": _fmt(ours),
        "floor": f"{floor_name} {_fmt(floor)}",
        "ratio": f"{ratio:.2f}",
        "goal": "–" if goal is None else f"<= {goal} ({'met' if ratio <= goal else 'not met'})",
    }


def _fmt(seconds: float) -> str:
    return f"{1e3 * seconds:.0f} ms" if seconds >= 1e-2 else f"{1e6 * seconds:.0f} us"


# ------------------------------------------------------------------ main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats and epochs (~1 min)")
    parser.add_argument("--out", type=Path, default=None, help="default: results/, not --quick")
    parser.add_argument("--rss-child", choices=RSS_CHILDREN, help=argparse.SUPPRESS)
    parser.add_argument("--export-child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--only",
        choices=("deploy",),
        help="time only these rows and print them (written only to --out)",
    )
    args = parser.parse_args()
    if args.rss_child:
        rss_child(args.rss_child, args.quick)
        return
    if args.export_child:
        export_child()
        return
    if args.only:
        single_thread()
        repeats, number = (3, 50) if args.quick else (9, 200)
        rows = deploy_rows(metaworld_demos(), metaworld_spaces(), repeats, number)
        lines = [
            f"`python -m benchmarks.speed --only {args.only}`: medians of {repeats} interleaved "
            "repeats, one thread.",
            "",
            *md_head("what", "ours", "floor in the same run", "ratio", "goal"),
            *(md_row(r["what"], r["ours"], r["floor"], r["ratio"], r["goal"]) for r in rows),
            "",
            machine_line(),
            "",
        ]
        publish("\n".join(lines), args.out)
        return
    if args.out is None and not args.quick:
        args.out = RESULTS / "speed.md"
    single_thread()
    repeats, number, epochs = (3, 50, 1) if args.quick else (9, 200, 5)
    demos, spaces = metaworld_demos(), metaworld_spaces()
    start, load_before = time.perf_counter(), os.getloadavg()[0]
    rows = training_rows(demos, spaces, repeats, epochs)
    rows += predict_rows(demos, spaces, repeats, number)
    rows += deploy_rows(demos, spaces, repeats, number)
    rows += export_rows(demos, spaces, repeats)
    rows += startup_rows(3 if args.quick else 5)
    rows += setup_rows(spaces, repeats)
    rows += fused_rows(demos, spaces, repeats)
    rows += subnormal_adam_rows(spaces, repeats, number)
    rows += evaluation_rows(demos, spaces, args.quick)
    rows += rss_rows(args.quick)
    rows += reproduction_rows()
    k = 4 if args.quick else 10
    runs, *intersection = intersection_runs(k)
    rows += batched_rows(
        "Intersection 200 transitions, 2x32 nets",
        runs,
        tuple(intersection),
        TINY,
        20 if args.quick else 200,
        max(1, repeats // 3),
        ("BC", "NoisyBC", "JointBC", "DeCIL"),
    )
    rows += dart_rows(k, tuple(intersection), 20 if args.quick else 200)
    big = [metaworld_demos() for _ in range(2 if args.quick else 4)]
    rows += batched_rows(
        "MetaWorld 4000 transitions, 4x256 nets",
        big,
        spaces,
        {},
        1 if args.quick else 3,
        max(1, repeats // 3),
    )
    lines = [
        "# Speed and scale",
        "",
        f"Generated by `python -m benchmarks.speed{' --quick' if args.quick else ''}` in one "
        f"process ({time.perf_counter() - start:.0f} s), one torch thread. Medians of {repeats} "
        "interleaved repeats of this thread's CPU time; each ratio is against the floor timed "
        "in the same run. Data: "
        f"{N_TRANSITIONS} drawer-close transitions (the cached scripted-expert demos, rows "
        f"repeated), batch {BATCH}, 4x256 nets; predict on one float64 observation "
        "(what the env returns). The floors: a hand-written loop of the same architecture, and "
        "the same weights run as bare `F.linear` calls on a ready float32 tensor, and for "
        "`OnnxPolicy` the same math in NumPy. The machine may be shared with other jobs (load "
        f"average {load_before:.1f} at the start of this run and {os.getloadavg()[0]:.1f} at its "
        f"end, on {os.cpu_count()} CPUs): read the ratios, not the absolute times.",
        "",
        *md_head("what", "ours", "floor in the same run", "ratio", "goal"),
        *(md_row(r["what"], r["ours"], r["floor"], r["ratio"], r["goal"]) for r in rows),
        "",
        "GPU: not measured. No device machine was lent to this issue, so the goal of the "
        'whole reproduction in < 20 min on one GPU machine is open; `device="auto"` runs '
        "training and evaluation on CUDA when present (data moved once, losses summed on the "
        "device).",
        "",
        f"imitation's BC: {'measured above' if importlib.util.find_spec('imitation') else 'not installed here, row skipped'}.",
        "",
        machine_line(),
        "",
    ]
    publish("\n".join(lines), args.out)


if __name__ == "__main__":
    main()
