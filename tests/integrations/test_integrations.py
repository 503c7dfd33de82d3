"""The integrations package: lazy imports, clear errors without the libraries, experts as SB3
policies (the issue's table rows that need neither imitation nor Minari)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.policies import BasePolicy

from sb3_decil import IntersectionExpert
from sb3_decil.envs.experts import ScriptedExpert

HAS_IMITATION = importlib.util.find_spec("imitation") is not None


def test_importing_sb3_decil_imports_neither_imitation_nor_minari():
    code = (
        "import sys, sb3_decil, sb3_decil.integrations, sb3_decil.integrations.minari; "
        "print(sorted(m for m in ('imitation', 'minari') if m in sys.modules))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "[]"


@pytest.mark.skipif(HAS_IMITATION, reason="imitation is installed")
def test_without_imitation_the_error_says_how_to_install():
    with pytest.raises(ImportError, match=r"pip install torch==2\.13\.0 imitation==1\.0\.1"):
        import sb3_decil.integrations.imitation  # noqa: F401


def test_scripted_experts_are_sb3_policies_without_parameters():
    expert = IntersectionExpert(seed=0)
    assert BasePolicy in ScriptedExpert.__mro__ and isinstance(expert, BasePolicy)
    assert list(expert.parameters()) == [] and expert.state_dict() == {}
    action, state = expert.predict(np.zeros(4, np.float32), deterministic=True)
    assert action.shape == (2,) and state is None


@pytest.mark.metaworld
def test_row_evaluate_under_noise_takes_the_metaworld_expert():
    pytest.importorskip("metaworld")
    from sb3_decil.envs.metaworld import make_metaworld_env, metaworld_expert
    from sb3_decil.evaluation import evaluate_under_noise

    expert = metaworld_expert("drawer-close-v3")
    assert isinstance(expert, BasePolicy)
    rows = evaluate_under_noise(
        expert,
        lambda seed: make_metaworld_env("drawer-close-v3", seed=seed, max_episode_steps=100),
        [0.0, 0.1],
        n_episodes=1,
        n_envs=1,
    )
    assert [row.n_episodes for row in rows] == [1, 1]
    assert isinstance(gym.make("sb3_decil/MetaWorld-drawer-close-v3", seed=0), gym.Env)
