"""Write the checkpoint fixtures of ``tests/data/test_policy_fixtures.py``: one tiny checkpoint
per supervised policy class and DeCIL inference mode, trained a few steps with a fixed seed, and
the actions it gave (``expected.npz``). Run from the repository root at the commit whose files
are to be kept (these were written at 3a21cd7, before the trainer refactor):

    python -m tests.data.checkpoints.make_fixtures
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from gymnasium import spaces

from sb3_decil import BC, DeCIL, Demos, DiffusionPolicy, JointBC, NoisyBC, StableBC

HERE = Path(__file__).parent
SETTINGS = {"hidden_dim": 16, "n_layers": 2, "seed": 0}
TRAINING = {"gradient_steps": 30, "batch_size": 64, "seed": 5}
CONFIGURATIONS = {
    "BC": (BC, {}),
    "NoisyBC": (NoisyBC, {"noise_std": 0.3}),
    "JointBC": (JointBC, {}),
    "StableBC": (StableBC, {"controlled_dims": [0, 1]}),
    "DiffusionPolicy": (DiffusionPolicy, {"n_diffusion_steps": 10, "n_inference_steps": 5}),
    "DeCIL": (DeCIL, {}),
    "DeCIL-joint": (DeCIL, {"variant": "joint", "noise_std_max": 0.6}),
    "DeCIL-filter": (DeCIL, {"inference": "filter", "context_noise_std": 0.1}),
    "DeCIL-adaptive": (DeCIL, {"inference": "adaptive_filter"}),
}
"""name -> (class, settings beyond SETTINGS)."""


def fixture_spaces() -> tuple[spaces.Box, spaces.Box]:
    """4-D observations, 2-D actions in [-2, 3] (not [-1, 1]: units must come back raw)."""
    return (
        spaces.Box(-np.inf, np.inf, (4,), np.float32),
        spaces.Box(-2.0, 3.0, (2,), np.float32),
    )


def fixture_demos() -> Demos:
    """Five episodes of 40 steps of a noisy linear system, in units far from 1."""
    rng = np.random.default_rng(0)
    obs = np.cumsum(rng.normal(size=(5, 41, 4)), axis=1) * np.array([1.0, 10.0, 0.1, 3.0])
    act = np.tanh(obs[:, :-1, :2] * np.array([0.5, 0.05])) * 2 + 0.5
    return Demos.from_arrays(
        obs[:, :-1].reshape(-1, 4).astype(np.float32),
        act.reshape(-1, 2).astype(np.float32),
        obs[:, 1:].reshape(-1, 4).astype(np.float32),
        np.repeat(np.arange(5), 40),
    )


def fixture_observations() -> np.ndarray:
    """(10, 4) observations: one noisy episode of the demos' system, then predicted in order."""
    demos = fixture_demos()
    rng = np.random.default_rng(1)
    return (demos.observations[:10] + rng.normal(size=(10, 4)) * [0.5, 5, 0.05, 1.5]).astype(
        np.float32
    )


def actions_along(policy: torch.nn.Module, observations: np.ndarray) -> np.ndarray:
    """The deterministic actions (T, act_dim) along ``observations`` (T, obs_dim), passing the
    recurrent state back as SB3 does (the first step starts an episode)."""
    state, actions = None, []
    for t, obs in enumerate(observations):
        action, state = policy.predict(
            obs[None], state, episode_start=np.array([t == 0]), deterministic=True
        )
        actions.append(action[0])
    return np.array(actions)


def trained(name: str) -> torch.nn.Module:
    """``name``'s configuration, trained as the fixtures were."""
    cls, extra = CONFIGURATIONS[name]
    torch.manual_seed(0)
    policy = cls(*fixture_spaces(), device="cpu", **SETTINGS, **extra)
    policy.learn_from_demos(fixture_demos(), **TRAINING)
    return policy


def main() -> None:
    torch.set_num_threads(1)
    expected = {}
    for name in CONFIGURATIONS:
        policy = trained(name)
        policy.save(HERE / f"{name}.safetensors")
        expected[name] = actions_along(policy, fixture_observations())
    np.savez(HERE / "expected.npz", **expected)


if __name__ == "__main__":
    main()
