"""The sensitivity-reduction ratio: closed-form linear cases, both protocols, seeds, errors, and
the DeCIL wrapper on tiny trained policies."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sb3_decil import BC, DeCIL, Demos, decil_sensitivity_ratio, sensitivity_ratio
from tests.helpers import TINY, box_space

PROTOCOL_KWARGS = {
    "paper": {"protocol": "paper"},
    "authors_code": {"protocol": "authors_code", "n_points": 400},
}


def _chi_mean(k: int) -> float:
    """E||z|| for z ~ N(0, I_k), up to the factor sqrt(2) that cancels in ratios."""
    return math.exp(math.lgamma((k + 1) / 2) - math.lgamma(k / 2))


def _manifold_data(dim: int, n: int = 400, step: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """States on the first axis of R^dim (the 'manifold'), each moving ``step`` along it."""
    states = np.zeros((n, dim))
    states[:, 0] = np.linspace(-2.0, 2.0, n)
    next_states = states.copy()
    next_states[:, 0] += step
    return states, next_states


@pytest.mark.parametrize("protocol", PROTOCOL_KWARGS)
@pytest.mark.parametrize("c", [0.0, 0.3, 1.0])
def test_scaled_rotation_at_a_fixed_point_gives_its_gain_exactly(protocol, c):
    """f(x) = A x, d(x, y) = c R y (R a rotation) at x* = 0: ||c R A eta|| = c ||A eta||."""
    a = np.array([[1.5, 0.4], [-0.2, 0.8]])
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    zeros = np.zeros((6, 2))
    result = sensitivity_ratio(
        lambda x: x @ a.T,
        lambda x, y: c * y @ rotation.T,
        zeros,
        zeros,
        sigma=0.1,
        **PROTOCOL_KWARGS[protocol],
    )
    assert result.ratio == pytest.approx(c, abs=1e-12)


@pytest.mark.parametrize("protocol", PROTOCOL_KWARGS)
@pytest.mark.parametrize(("dim", "kept"), [(2, 1), (3, 1), (5, 2)])
def test_projection_onto_the_manifold_matches_the_closed_form(protocol, dim, kept):
    """f moves states along the manifold exactly, d keeps ``kept`` of ``dim`` coordinates:
    rho = E||P eta|| / E||eta|| = chi_kept mean / chi_dim mean (2/pi for 1 of 2), for the
    Gaussian and (since eta = |eta| u with u uniform on the sphere) the disk alike."""
    states, next_states = _manifold_data(dim)
    shift = next_states[0] - states[0]
    keep = np.zeros(dim)
    keep[:kept] = 1.0
    result = sensitivity_ratio(
        lambda x: x + shift,
        lambda x, y: y * keep,
        states,
        next_states,
        sigma=0.05,
        n_samples=200,
        seed=1,
        **PROTOCOL_KWARGS[protocol],
    )
    expected = _chi_mean(kept) / _chi_mean(dim)
    if (dim, kept) == (2, 1):
        assert expected == pytest.approx(2 / math.pi)
    assert result.ratio == pytest.approx(expected, abs=0.01)


def test_sensitivities_have_the_units_of_each_protocol():
    """Gaussian: S_f = E||eta|| = sigma sqrt(pi/2) in 2-D; disk: ||r u|| / r = 1 exactly."""
    zeros = np.zeros((300, 2))
    paper = sensitivity_ratio(lambda x: x, lambda x, y: y, zeros, zeros, 0.2, n_samples=200)
    assert paper.sensitivity_f == pytest.approx(0.2 * math.sqrt(math.pi / 2), rel=0.01)
    code = sensitivity_ratio(
        lambda x: x, lambda x, y: y, zeros, zeros, 0.2, protocol="authors_code"
    )
    assert code.sensitivity_f == pytest.approx(1.0, abs=1e-12)
    assert len(code.per_state_ratio) == 5


def test_the_paper_averages_ratios_the_code_takes_a_ratio_of_means():
    """f overshoots by 1 at x = 10 and by 0.01 at x = 0; d keeps half and a quarter of that
    error: rho = 0.5 and 0.25 per state. The paper averages them (0.375); the authors' ratio
    of means weighs the state where f errs most (~0.5)."""
    states = np.array([[0.0], [10.0]])

    def f(x: np.ndarray) -> np.ndarray:
        return x + np.where(x > 5, 1.0, 0.01)

    def d(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return x + np.where(x > 5, 0.5, 0.25) * (y - x)

    paper = sensitivity_ratio(f, d, states, states, 1e-6)
    np.testing.assert_allclose(paper.per_state_ratio, [0.25, 0.5], atol=1e-3)
    assert paper.ratio == pytest.approx(0.375, abs=1e-3)
    code = sensitivity_ratio(f, d, states, states, 1e-6, protocol="authors_code", n_points=2)
    assert code.ratio == pytest.approx(code.sensitivity_fd / code.sensitivity_f)
    assert code.ratio > 0.45


def test_identity_denoiser_gives_one_and_a_constant_at_the_goal_gives_zero():
    rng = np.random.default_rng(0)
    states = rng.normal(size=(50, 3))
    next_states = np.sin(states) + 0.1 * rng.normal(size=(50, 3))
    identity = sensitivity_ratio(np.sin, lambda x, y: y, states, next_states, 0.1)
    assert identity.ratio == pytest.approx(1.0, abs=1e-12)
    goal = np.array([1.0, -2.0, 0.5])
    at_goal = np.tile(goal, (50, 1))
    constant = sensitivity_ratio(
        np.sin, lambda x, y: np.tile(goal, (len(x), 1)), states, at_goal, 0.1
    )
    assert constant.ratio == 0.0 and constant.sensitivity_f > 0


@pytest.mark.parametrize("protocol", PROTOCOL_KWARGS)
def test_same_seed_same_result_other_seed_other_result(protocol):
    rng = np.random.default_rng(3)
    states, next_states = rng.normal(size=(40, 2)), rng.normal(size=(40, 2))

    def measure(seed: int) -> np.ndarray:
        return sensitivity_ratio(
            np.tanh, lambda x, y: 0.5 * (y + np.cos(x)), states, next_states, 0.1, seed=seed,
            protocol=protocol,
        ).per_state_ratio  # fmt: skip

    np.testing.assert_array_equal(measure(7), measure(7))
    assert not np.array_equal(measure(7), measure(8))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"next_states": np.zeros((4, 3))}, "same shape"),
        ({"states": np.zeros(4), "next_states": np.zeros(4)}, r"shape \(N, state_dim\)"),
        ({"states": np.zeros((0, 2)), "next_states": np.zeros((0, 2))}, "empty"),
        ({"states": np.array([[0.0, np.nan]] * 4)}, "NaN or inf"),
        ({"next_states": np.array([[np.inf, 0.0]] * 4)}, "NaN or inf"),
        ({"sigma": 0.0}, "sigma must be"),
        ({"sigma": -0.1}, "sigma must be"),
        ({"sigma": float("nan")}, "sigma must be"),
        ({"protocol": "gaussian"}, "protocol must be one of"),
        ({"n_samples": 0}, "n_samples"),
        ({"sigma": "0.1"}, "sigma must be a finite number > 0, got '0.1'"),
        ({"sigma": None}, "sigma must be"),
        ({"n_samples": 2.5}, "n_samples must be an int >= 1, got 2.5"),
        ({"n_points": 0}, "n_points must be an int >= 1"),
        ({"seed": -1}, "seed must be an int >= 0, got -1"),
        ({"seed": 1.5}, "seed must be an int >= 0, got 1.5"),
        ({"seed": "a"}, "seed must be an int >= 0, got 'a'"),
        ({"f": lambda x: x[:, :1]}, r"f must return shape \(4, 2\)"),
        ({"d": lambda x, y: y * np.nan}, "d returned NaN"),
        ({"f": lambda x: np.ones_like(x), "next_states": np.ones((4, 2))}, "S_f = 0"),
    ],
)
def test_bad_input_raises_a_value_error_that_names_it(kwargs, message):
    arguments = {
        "f": lambda x: 2 * x,
        "d": lambda x, y: y,
        "states": np.zeros((4, 2)),
        "next_states": np.zeros((4, 2)),
        "sigma": 0.1,
        **kwargs,
    }
    with pytest.raises(ValueError, match=message):
        sensitivity_ratio(**arguments)


# ---------------------------------------------------------------------- DeCIL wrapper
@pytest.fixture(scope="module")
def sine_demos() -> Demos:
    """5 episodes of 100 steps along y = sin(2 t + phase), x = t / 3."""
    t = np.linspace(0, 2 * np.pi, 101)
    episodes = [
        np.stack([t / 3, np.sin(2 * t + phase)], axis=1) for phase in np.linspace(0, 0.5, 5)
    ]
    return Demos.from_arrays(
        np.concatenate([e[:-1] for e in episodes]),
        np.zeros((500, 1)),
        np.concatenate([e[1:] for e in episodes]),
        np.repeat(np.arange(5), 100),
    )


def _decil(demos: Demos, n_epochs: int, **kwargs) -> DeCIL:
    policy = DeCIL(box_space(2), box_space(1), seed=0, **TINY, **kwargs)
    if n_epochs:
        policy.learn_from_demos(demos, n_epochs=n_epochs)
    else:
        policy.fit_normalizers(demos)
    return policy


def test_a_denoiser_trained_with_noise_contracts_more_than_an_untrained_one(sine_demos):
    """With d = y - eps(x, y) an untrained d is close to the identity (rho ~ 0.9 against this
    f); trained on noisy next states it pulls f's errors back towards the sine (rho ~ 0.75)."""
    trained = _decil(sine_demos, 200, noise_std=0.3, residual="next_state")
    untrained = _decil(sine_demos, 0, noise_std=0.3, residual="next_state")
    untrained.dynamics.load_state_dict(trained.dynamics.state_dict())  # the same f
    ratios = {
        name: decil_sensitivity_ratio(policy, sine_demos, 0.2).ratio
        for name, policy in (("trained", trained), ("untrained", untrained))
    }
    assert all(np.isfinite(list(ratios.values())))
    assert ratios["trained"] < 0.9 * ratios["untrained"], ratios
    assert ratios["untrained"] > 0.8, ratios


@pytest.mark.parametrize("variant", ["state_only", "joint"])
def test_wrapper_units_and_inputs(sine_demos, variant):
    """Without normalization, raw and normalized units are the same measurement; arrays and
    Demos too; with normalization the units (and sigma's meaning) differ."""
    plain = _decil(sine_demos, 20, variant=variant, normalization="none")
    raw = decil_sensitivity_ratio(plain, sine_demos, 0.1, units="raw", seed=2)
    normalized = decil_sensitivity_ratio(plain, sine_demos, 0.1, seed=2)
    arrays = (sine_demos.observations, sine_demos.next_observations)
    from_arrays = decil_sensitivity_ratio(plain, arrays, 0.1, units="raw", seed=2)
    assert raw.ratio == pytest.approx(normalized.ratio, rel=1e-6)
    assert raw.ratio == from_arrays.ratio and np.isfinite(raw.ratio)
    standard = _decil(sine_demos, 20, variant=variant)
    in_std = decil_sensitivity_ratio(standard, sine_demos, 0.1, seed=0)
    in_raw = decil_sensitivity_ratio(standard, sine_demos, 0.1, units="raw", seed=0)
    assert np.isfinite(in_std.ratio) and in_std.ratio != pytest.approx(in_raw.ratio)
    # the raw maps are the normalized ones behind the normalizer, inputs and outputs alike
    f_raw, d_raw = standard.next_state_maps("raw")
    f_norm, d_norm = standard.next_state_maps("normalized")
    normalizer = standard.obs_normalizer
    states, candidates = sine_demos.observations[:8], sine_demos.next_observations[:8] + 0.05

    def norm(x):
        return normalizer(torch.as_tensor(x)).numpy()

    def raw(x):
        return normalizer.unnormalize(torch.as_tensor(x)).numpy()

    np.testing.assert_allclose(f_raw(states), raw(f_norm(norm(states))), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        d_raw(states, candidates), raw(d_norm(norm(states), norm(candidates))), rtol=1e-5, atol=1e-6
    )
    assert np.abs(f_raw(states) - f_norm(states)).max() > 1e-2  # the units differ here


def test_wrapper_rejects_what_it_cannot_measure(sine_demos):
    with pytest.raises(TypeError, match="must be a DeCIL"):
        decil_sensitivity_ratio(BC(box_space(2), box_space(1), **TINY), sine_demos, 0.1)
    with pytest.raises(RuntimeError, match="not trained"):
        decil_sensitivity_ratio(DeCIL(box_space(2), box_space(1), **TINY), sine_demos, 0.1)
    policy = _decil(sine_demos, 0)
    with pytest.raises(ValueError, match="2 columns"):
        decil_sensitivity_ratio(policy, (np.zeros((3, 3)), np.zeros((3, 3))), 0.1)
    with pytest.raises(ValueError, match="units must be one of"):
        decil_sensitivity_ratio(policy, sine_demos, 0.1, units="metres")
    for data in (np.zeros((3, 2)), (np.zeros((3, 2)),) * 3):
        with pytest.raises(TypeError, match=r"a \(states, next_states\) pair"):
            decil_sensitivity_ratio(policy, data, 0.1)
