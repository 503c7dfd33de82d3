"""Every declared setting of every supervised policy is honoured: changing it to another valid
value changes training or behaviour, or it is listed in :data:`NO_EFFECT` with the reason."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from sb3_decil import BC, DeCIL, Demos, DiffusionPolicy, JointBC, NoisyBC, RecurrentBC, StableBC
from sb3_decil.algorithms import DART, MOReL
from tests.helpers import POLICY_FACTORIES, box_space

BASE = {"hidden_dim": 8, "n_layers": 2, "seed": 0}
TRAINING = {"gradient_steps": 12, "batch_size": 32, "seed": 3}
CONFIGURATIONS = {
    "BC": (BC, {}),
    "NoisyBC": (NoisyBC, {}),
    "JointBC": (JointBC, {}),
    "StableBC": (StableBC, {"controlled_dims": (0, 1)}),
    # enough steps that its samples leave the clamp range's bounds
    "DiffusionPolicy": (DiffusionPolicy, {"n_diffusion_steps": 20}),
    "DeCIL": (DeCIL, {}),
    "DeCIL-joint-range": (DeCIL, {"variant": "joint", "noise_std_max": 0.5}),
    "DeCIL-unrolled": (DeCIL, {"unroll": "adaptive_filter", "unroll_window": 4}),
    "RecurrentBC": (RecurrentBC, {"window": 4, "recurrent_dim": 8}),
}
"""name -> (class, settings beyond BASE): every supervised class, some in two modes."""
STEPS = {"DiffusionPolicy": 600}

ALTERNATIVE = {
    "hidden_dim": 12,
    "n_layers": 3,
    "seed": None,  # its own test: test_harness's test_training_seed_alone_changes_the_weights
    "noise_std_max": 0.6,
    "action_noise_std": 0.5,
    "clip_margin": None,
    "controlled_dims": (1, 0),
    "n_diffusion_steps": 30,
    "penalty_rows": 8,
    "window": 3,
    "unroll": "filter",
}
"""Alternative values where the rule-derived one (another choice, a flipped bool, x2 or / 2
within the range) does not fit."""

UNROLL_SETTINGS = (
    "unroll_window",
    "unroll_noise_std",
    "unroll_noise_std_max",
    "unroll_clean_fraction",
)
NO_EFFECT = {
    ("DeCIL", "action_noise_std"): "the noisy action exists in the joint variant only",
    ("DeCIL-unrolled", "action_noise_std"): "the noisy action exists in the joint variant only",
    **{
        (name, setting): "the unrolled training's settings need unroll"
        for name in ("DeCIL", "DeCIL-joint-range")
        for setting in UNROLL_SETTINGS
    },
}
"""(configuration, setting) -> why changing it changes nothing in that configuration."""


def _demos() -> Demos:
    """Episodes of a 4-D system whose last dim barely moves (std below ``std_floor``)."""
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(4):
        x = np.cumsum(rng.normal(size=(21, 4)) * [1.0, 0.5, 2.0, 1e-4], axis=0)
        episodes.append(
            {
                "observations": x.astype(np.float32),
                "actions": np.tanh(x[:-1, :2]).astype(np.float32),
            }
        )
    return Demos.from_episodes(episodes)


def _behaviour(name: str, overrides: dict) -> np.ndarray:
    """The trained weights and the actions along a noisy episode (state passed back) after a
    short training, as one vector."""
    cls, extra = CONFIGURATIONS[name]
    torch.manual_seed(0)
    policy = cls(box_space(4), box_space(2), **{**BASE, **extra, **overrides})
    demos = _demos()
    policy.learn_from_demos(demos, **{**TRAINING, "gradient_steps": STEPS.get(name, 12)})
    rng = np.random.default_rng(1)
    observations = demos.observations[:12] + rng.normal(size=(12, 4)).astype(np.float32) * 0.3
    state, actions = None, []
    for t, obs in enumerate(observations):
        action, state = policy.predict(obs, state, np.array([t == 0]), deterministic=True)
        actions.append(action)
    assert np.isfinite(actions).all()
    weights = [t.detach().double().ravel().numpy() for t in policy.state_dict().values()]
    return np.concatenate([np.ravel(actions), *weights])


def _alternative(field: dataclasses.Field, value):
    if field.name in ALTERNATIVE:
        return ALTERNATIVE[field.name]
    rule = field.metadata.get("rule", {})
    if rule.get("choices"):
        choices = list(rule["choices"])
        return choices[(choices.index(value) + 1) % len(choices)]
    if isinstance(value, bool):
        return not value
    high = rule.get("high")
    if isinstance(value, int):
        return value + 1 if high is None or value + 1 <= high else value - 1
    if isinstance(value, float):
        if value == 0:
            return 0.1
        return value * 2 if high is None or value * 2 <= high else value / 2
    raise AssertionError(f"no alternative for {field.name}={value!r}: add it to ALTERNATIVE")


def _cases() -> list[tuple[str, str]]:
    return [
        (name, field.name)
        for name, (cls, _) in CONFIGURATIONS.items()
        for field in dataclasses.fields(cls.Hyperparameters)
        if field.name != "seed"
    ]


def test_every_supervised_class_is_covered():
    classes = {type(make(box_space(4), box_space(2), **BASE)) for make in POLICY_FACTORIES.values()}
    assert classes - {DART, MOReL} <= {cls for cls, _ in CONFIGURATIONS.values()}


@pytest.fixture(scope="module")
def baselines() -> dict[str, np.ndarray]:
    return {name: _behaviour(name, {}) for name in CONFIGURATIONS}


@pytest.mark.parametrize(("name", "setting"), _cases(), ids=lambda v: str(v))
def test_changing_a_setting_changes_training_or_behaviour(name, setting, baselines):
    cls, extra = CONFIGURATIONS[name]
    current = cls(box_space(4), box_space(2), **BASE, **extra).hyperparameters
    field = next(f for f in dataclasses.fields(current) if f.name == setting)
    value = getattr(current, setting)
    alternative = _alternative(field, value)
    assert alternative != value
    changed = _behaviour(name, {setting: alternative})
    same = changed.shape == baselines[name].shape and np.array_equal(changed, baselines[name])
    if (name, setting) in NO_EFFECT:
        assert same, f"{setting} now has an effect in {name}: drop it from NO_EFFECT"
    else:
        assert not same, f"{name}: {setting}={alternative!r} (not {value!r}) changed nothing"
