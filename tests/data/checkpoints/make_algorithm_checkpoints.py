"""Writes the DART and MOReL checkpoints of this folder and their expected actions.

Run once, at commit 5854d54 (before DART and MOReL became algorithm objects owning their
learner), as ``python -m tests.data.checkpoints.make_algorithm_checkpoints``;
``tests/algorithms/test_old_checkpoints.py`` loads the files with the current code and checks
that they act as they did then. Rerunning it with later code would only test that code
against itself.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from sb3_decil import Demos, IntersectionExpert
from sb3_decil.algorithms import DART, MOReL
from sb3_decil.envs import INTERSECTION_ID

FOLDER = Path(__file__).resolve().parent
TINY = {"hidden_dim": 16, "n_layers": 2}
MOREL_TINY = {
    **TINY,
    "n_models": 2,
    "rl_steps": 64,
    "rl_n_envs": 1,
    "rl_n_steps": 64,
    "policy_net_arch": (16, 16),
}


def observations() -> np.ndarray:
    """(40, 4) fixed observations: in the demos' region and far off it."""
    rng = np.random.default_rng(7)
    return np.concatenate([rng.uniform(-10, 10, (30, 4)), rng.uniform(-40, 40, (10, 4))]).astype(
        np.float32
    )


def make_checkpoints() -> None:
    env = gym.make(INTERSECTION_ID)
    spaces = (env.observation_space, env.action_space)
    demos = Demos.collect(env, IntersectionExpert(), n_episodes=3, seed=0)
    policies = {
        "dart_bc": DART(*spaces, seed=0, **TINY),
        "dart_decil": DART(
            *spaces, seed=1, learner="DeCIL", learner_options={"variant": "joint"}, **TINY
        ),
        "morel": MOReL(*spaces, seed=2, **MOREL_TINY),
    }
    for name, policy in policies.items():
        if isinstance(policy, DART):
            policy.learn_from_demos(demos, gradient_steps=20)
            policy.learn_from_expert(
                lambda seed: gym.make(INTERSECTION_ID),
                IntersectionExpert(),
                n_iterations=1,
                episodes_per_iteration=1,
                gradient_steps=20,
            )
        else:
            policy.learn_from_demos(demos, gradient_steps=20)
        policy.save(FOLDER / f"{name}.safetensors")
        obs = observations()
        actions = policy.predict(obs, deterministic=True)[0]
        extra = (
            {"noise_covariance": policy.noise_covariance.numpy()}
            if isinstance(policy, DART)
            else {
                "threshold": np.float64(policy.usad_threshold),
                "disagreement": policy.disagreement(obs, actions),
                "reward": policy.predict_reward(obs, actions),
            }
        )
        np.savez(
            FOLDER / f"{name}.npz",
            observations=obs,
            actions=actions,
            **extra,
        )


if __name__ == "__main__":
    make_checkpoints()
