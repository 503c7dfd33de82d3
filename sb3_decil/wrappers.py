"""Evaluation-time sensor and actuator noise as Gymnasium wrappers.

Two wrappers reproduce the DeCIL paper's noise protocol (CCIL ``evaluate_on_environment``):

* :class:`ObservationNoise` perturbs only what the policy sees (the observation returned by
  ``reset`` and ``step``); the simulator state is untouched, so the noise is not cumulative.
* :class:`ActionNoise` perturbs the action before it reaches the wrapped env.

Both support four modes (``n`` is ``level``; ``std`` a per-dim scale of the space's shape in
its raw units, default ones, used by every mode but ``"mix"``):

* ``"mix"`` (the paper's protocol): ``x <- (1 - n) * x + n * s`` where ``s`` is a sample of the
  wrapper's Box space drawn like ``gymnasium.spaces.Box.sample``: uniform on dims bounded on both
  sides, ``N(0, 1)`` on unbounded dims, ``low + Exp(1)`` on dims bounded below only and
  ``high - Exp(1)`` on dims bounded above only. Requires ``0 <= n <= 1``.
* ``"gaussian"``: ``x <- x + n * std * N(0, I)``, i.i.d. over steps. Requires ``n >= 0``.
* ``"ou"`` (a drifting sensor): ``x_t <- x_t + n * std * z_t`` where each dim of ``z`` is an
  Ornstein-Uhlenbeck process sampled once per step, ``z_t = rho * z_{t-1} + sqrt(1 - rho**2) *
  N(0, 1)`` with ``rho = exp(-1 / time_constant)`` (``time_constant`` in steps, default
  :data:`DEFAULT_TIME_CONSTANT`), started at ``z_0 ~ N(0, 1)`` after every ``reset``: a
  stationary std of ``n * std`` per dim, as the Gaussian mode's, and a lag-k autocorrelation of
  ``rho**k``. Requires ``n >= 0``.
* ``"outliers"`` (a spiking sensor): each dim of each reading is, independently with
  probability ``outlier_rate`` (default :data:`DEFAULT_OUTLIER_RATE`), off by
  ``+-outlier_scale * n * std`` (default scale :data:`DEFAULT_OUTLIER_SCALE`, either sign with
  probability 1/2), and exact otherwise: a mean squared error per dim of ``outlier_rate *
  outlier_scale**2 * (n * std)**2``. Requires ``n >= 0``.

Samples come from the wrapper's own ``np.random.Generator`` (never the space's or the env's), so
the env's randomness is unchanged. ``reset(seed=s)`` re-creates that generator from ``s`` (mixed
with a per-class constant, so observation and action streams differ) and passes ``s`` on to the
wrapped env; ``reset()`` without a seed keeps the stream running. Every ``reset`` restarts the
``"ou"`` process (the other modes keep no state between readings). ``level == 0`` is the exact
identity and draws nothing. Outputs have the space's dtype. Spaces and ``info`` are passed through.
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

__all__ = [
    "DEFAULT_OUTLIER_RATE",
    "DEFAULT_OUTLIER_SCALE",
    "DEFAULT_TIME_CONSTANT",
    "NOISE_MODES",
    "SCALED_NOISE_MODES",
    "ActionNoise",
    "ObservationNoise",
    "check_noise_level",
    "mode_settings",
    "sample_box",
]

#: The noise modes accepted by :class:`ObservationNoise` and :class:`ActionNoise`.
NOISE_MODES = ("mix", "gaussian", "ou", "outliers")
#: The modes that ``std`` scales (all but ``"mix"``).
SCALED_NOISE_MODES = ("gaussian", "ou", "outliers")
#: Time constant of mode ``"ou"``, in steps: the noise's autocorrelation decays as exp(-lag / 10).
DEFAULT_TIME_CONSTANT = 10.0
#: Share of readings (per dim) that mode ``"outliers"`` corrupts.
DEFAULT_OUTLIER_RATE = 0.03
#: Error of a corrupted reading in mode ``"outliers"``, in units of ``level * std``.
DEFAULT_OUTLIER_SCALE = 6.0


def check_noise_level(level: Any, mode: Any, owner: str) -> float:
    """``level`` as a float after checking it and ``mode`` (ValueError naming ``owner``): the
    mode one of :data:`NOISE_MODES`, the level a finite number >= 0 (<= 1 for ``"mix"``)."""
    if not isinstance(mode, str) or mode not in NOISE_MODES:
        raise ValueError(
            f"{owner}: unknown mode {mode!r}; allowed modes are {', '.join(map(repr, NOISE_MODES))}"
        )
    not_numeric = isinstance(level, np.ndarray) and level.dtype.kind not in "fiu"
    if isinstance(level, bool | np.bool_ | str | bytes) or not_numeric:
        raise ValueError(f"{owner}: level must be a number, got {level!r}")
    try:
        level_f = float(level)  # numpy and torch scalars and 0-d arrays too
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: level must be a number, got {level!r}") from None
    if math.isnan(level_f) or math.isinf(level_f):
        raise ValueError(f"{owner}: level must be a finite number, got {level!r}")
    if level_f < 0.0:
        raise ValueError(f"{owner}: level must be >= 0, got {level!r}")
    if mode == "mix" and level_f > 1.0:
        raise ValueError(
            f"{owner}: level must be in [0, 1] for mode 'mix' (a convex mix), got {level!r}"
        )
    return level_f


def sample_box(space: spaces.Box, rng: np.random.Generator) -> np.ndarray:
    """Draw one sample of a float Box with ``rng``, the way ``Box.sample`` does.

    Returns a float64 array of shape ``space.shape``: uniform on ``[low, high]`` for dims bounded
    on both sides, ``N(0, 1)`` on unbounded dims, ``low + Exp(1)`` on dims bounded below only and
    ``high - Exp(1)`` on dims bounded above only. The space's own generator is not used.
    """
    low = np.asarray(space.low, dtype=np.float64)
    high = np.asarray(space.high, dtype=np.float64)
    below = np.isfinite(low)
    above = np.isfinite(high)
    unbounded = ~below & ~above
    low_only = below & ~above
    high_only = ~below & above
    bounded = below & above

    sample = np.empty(space.shape, dtype=np.float64)
    sample[unbounded] = rng.normal(size=int(unbounded.sum()))
    sample[low_only] = low[low_only] + rng.exponential(size=int(low_only.sum()))
    sample[high_only] = high[high_only] - rng.exponential(size=int(high_only.sum()))
    sample[bounded] = rng.uniform(low=low[bounded], high=high[bounded], size=int(bounded.sum()))
    return sample


def _mode_setting(
    owner: str,
    name: str,
    value: Any,
    default: float,
    mode: str,
    wanted: str,
    high: float | None = None,
) -> float | None:
    """A setting of mode ``wanted`` only: ``value`` checked as a finite number > 0 (<= ``high``)
    or ``default`` when None, in mode ``wanted``; None in another mode, where a value given is
    a ValueError naming ``name``."""
    if mode != wanted:
        if value is not None:
            raise ValueError(f"{owner}: {name} sets mode {wanted!r} only; mode {mode!r} ignores it")
        return None
    if value is None:
        return default
    if isinstance(value, bool | np.bool_ | str | bytes):
        raise ValueError(f"{owner}: {name} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: {name} must be a number, got {value!r}") from None
    if not math.isfinite(number) or number <= 0.0 or (high is not None and number > high):
        bound = "" if high is None else f" and <= {high:g}"
        raise ValueError(f"{owner}: {name} must be a finite number > 0{bound}, got {value!r}")
    return number


def mode_settings(
    owner: str,
    mode: str,
    time_constant: Any = None,
    outlier_rate: Any = None,
    outlier_scale: Any = None,
) -> tuple[float | None, float | None, float | None]:
    """(time_constant, outlier_rate, outlier_scale) of a noise wrapper in ``mode``: each given
    value checked, a default for its own mode, None in another (where a value given is a
    ValueError naming ``owner``)."""
    return (
        _mode_setting(owner, "time_constant", time_constant, DEFAULT_TIME_CONSTANT, mode, "ou"),
        _mode_setting(
            owner, "outlier_rate", outlier_rate, DEFAULT_OUTLIER_RATE, mode, "outliers", high=1.0
        ),
        _mode_setting(
            owner, "outlier_scale", outlier_scale, DEFAULT_OUTLIER_SCALE, mode, "outliers"
        ),
    )


class _NoiseWrapper(gym.Wrapper):
    """Shared machinery of :class:`ObservationNoise` and :class:`ActionNoise`."""

    #: Mixed into the seed so different wrapper classes get different streams for one seed.
    _SEED_SALT: int = 0
    #: Which space the wrapper perturbs, for messages: "observation" or "action".
    _WHAT: str = ""

    def __init__(
        self,
        env: gym.Env,
        level: float,
        mode: str = "mix",
        std: np.ndarray | None = None,
        *,
        time_constant: float | None = None,
        outlier_rate: float | None = None,
        outlier_scale: float | None = None,
    ) -> None:
        super().__init__(env)
        space = self._noise_space()
        name = type(self).__name__
        if not isinstance(space, spaces.Box):
            raise ValueError(
                f"{name}: only Box spaces are supported, got {self._WHAT} space "
                f"{type(space).__name__} ({space!r})"
            )
        if not np.issubdtype(space.dtype, np.floating):
            raise ValueError(
                f"{name}: only Box spaces with a floating-point dtype are supported, got "
                f"{self._WHAT} space dtype {space.dtype}"
            )
        level_f = check_noise_level(level, mode, name)
        if std is not None and mode not in SCALED_NOISE_MODES:
            raise ValueError(
                f"{name}: std scales modes {', '.join(map(repr, SCALED_NOISE_MODES))} only; "
                f"mode {mode!r} ignores it"
            )
        self._time_constant, self._outlier_rate, self._outlier_scale = mode_settings(
            name, mode, time_constant, outlier_rate, outlier_scale
        )

        std_arr: np.ndarray | None = None
        if std is not None:
            try:
                std_arr = np.array(std, dtype=np.float64)
            except (TypeError, ValueError) as error:
                raise ValueError(f"{name}: std must be an array of numbers, got {error}") from None
            if std_arr.shape != space.shape:
                raise ValueError(
                    f"{name}: std has shape {std_arr.shape} but the {self._WHAT} space has shape "
                    f"{space.shape}; they must match"
                )
            if not np.all(np.isfinite(std_arr)) or np.any(std_arr < 0):
                raise ValueError(f"{name}: std must be finite and >= 0 in every dim")
            std_arr.setflags(write=False)

        self._space: spaces.Box = space
        self._level = level_f
        self._mode = mode
        self._std = std_arr
        self._rng = np.random.default_rng()
        self._drift: np.ndarray | None = None  # mode "ou": z_t, None until the episode's first

    # -- to be provided by subclasses -------------------------------------------------------------
    def _noise_space(self) -> gym.Space:
        raise NotImplementedError

    # -- public read-only attributes --------------------------------------------------------------
    @property
    def level(self) -> float:
        """The noise level ``n`` (a fraction in mix mode, a std multiplier in the others)."""
        return self._level

    @property
    def mode(self) -> str:
        """One of :data:`NOISE_MODES`."""
        return self._mode

    @property
    def std(self) -> np.ndarray | None:
        """Per-dim scale of the modes but mix (shape of the space, raw units), or None for ones."""
        return self._std

    @property
    def time_constant(self) -> float | None:
        """Mode ``"ou"``: the drift's time constant in steps (None in the other modes)."""
        return self._time_constant

    @property
    def outlier_rate(self) -> float | None:
        """Mode ``"outliers"``: the probability that a reading's dim is corrupted (else None)."""
        return self._outlier_rate

    @property
    def outlier_scale(self) -> float | None:
        """Mode ``"outliers"``: a corrupted dim's error in units of ``level * std`` (else None)."""
        return self._outlier_scale

    @property
    def noise_rng(self) -> np.random.Generator:
        """The wrapper's own generator (distinct from the env's and the space's)."""
        return self._rng

    # -- noise --------------------------------------------------------------------------------------
    def _seed_noise(self, seed: int) -> None:
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), self._SEED_SALT]))

    def perturb(self, x: Any) -> Any:
        """Return ``x`` with noise applied (shape of the space, its dtype, raw units).

        At ``level == 0`` the very same object is returned and no random number is drawn.
        """
        if self._level == 0.0:
            return x
        space = self._space
        arr = np.asarray(x, dtype=np.float64)
        if arr.shape != space.shape:
            raise ValueError(
                f"{type(self).__name__}: {self._WHAT} has shape {arr.shape} but the "
                f"{self._WHAT} space has shape {space.shape}"
            )
        n = self._level
        if self._mode == "mix":
            out = (1.0 - n) * arr + n * sample_box(space, self._rng)
        else:
            if self._mode == "gaussian":
                noise = self._rng.standard_normal(size=space.shape)
            elif self._mode == "ou":
                noise = self._next_drift()
            else:
                noise = self._outlier_errors()
            if self._std is not None:
                noise = self._std * noise
            out = arr + n * noise
        # Huge levels saturate at the dtype's largest finite value instead of overflowing to inf.
        limit = np.finfo(cast(np.dtype[np.floating], space.dtype)).max  # a float Box (__init__)
        return np.clip(out, -limit, limit).astype(space.dtype, copy=False)

    def _next_drift(self) -> np.ndarray:
        """Mode ``"ou"``: the unit process z_t of this reading (float64, the space's shape)."""
        shock = self._rng.standard_normal(size=self._space.shape)
        assert self._time_constant is not None  # set in mode "ou"
        if self._drift is None:  # the episode's first reading: the stationary N(0, 1)
            self._drift = shock
        else:
            rho = math.exp(-1.0 / self._time_constant)
            self._drift = rho * self._drift + math.sqrt(1.0 - rho * rho) * shock
        return self._drift

    def _outlier_errors(self) -> np.ndarray:
        """Mode ``"outliers"``: +-outlier_scale on the dims hit (probability outlier_rate each,
        either sign alike), 0 elsewhere (float64, the space's shape)."""
        u = self._rng.random(size=self._space.shape)
        rate, scale = self._outlier_rate, self._outlier_scale
        assert rate is not None and scale is not None  # set in mode "outliers"
        sign = np.where(u < 0.5 * rate, 1.0, -1.0)
        return np.where(u < rate, sign * scale, 0.0)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._seed_noise(seed)
        self._drift = None  # an episode's noise process starts afresh
        return self.env.reset(seed=seed, options=options)

    def __repr__(self) -> str:
        return f"<{type(self).__name__}(level={self._level}, mode={self._mode!r}){self.env}>"


class ObservationNoise(_NoiseWrapper):
    """Sensor noise: perturbs the observation returned by ``reset`` and ``step``.

    Only the policy's view changes; the wrapped env's state is untouched, so the next observation
    is clean again before its own noise. Observations keep the shape and dtype of
    ``observation_space`` (float32 stays float32; a float64 env, such as raw MetaWorld, stays float64).

    Args:
        env: the env to wrap; its ``observation_space`` must be a float ``Box``.
        level: noise level ``n``: in ``[0, 1]`` for ``"mix"``, ``>= 0`` for the other modes.
        mode: ``"mix"`` (``(1 - n) * obs + n * observation_space sample``), ``"gaussian"``
            (``obs + n * std * N(0, I)``), ``"ou"`` (drift) or ``"outliers"`` (spikes); see
            :mod:`sb3_decil.wrappers`.
        std: per-dim scale of shape ``observation_space.shape`` in raw observation units, used by
            every mode but mix (default ones); a ValueError in mix mode.
        time_constant: mode ``"ou"``: the drift's time constant in steps, > 0 (default
            :data:`DEFAULT_TIME_CONSTANT`); a ValueError in another mode.
        outlier_rate: mode ``"outliers"``: the probability that a dim of a reading is corrupted,
            in (0, 1] (default :data:`DEFAULT_OUTLIER_RATE`); a ValueError in another mode.
        outlier_scale: mode ``"outliers"``: a corrupted dim's error in units of ``n * std``, > 0
            (default :data:`DEFAULT_OUTLIER_SCALE`); a ValueError in another mode.
    """

    _SEED_SALT = 0x6F6273  # "obs"
    _WHAT = "observation"

    def _noise_space(self) -> gym.Space:
        return self.env.observation_space

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = super().reset(seed=seed, options=options)
        return self.perturb(obs), info

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.perturb(obs), reward, terminated, truncated, info


class ActionNoise(_NoiseWrapper):
    """Actuator noise: perturbs the action before it is passed to the wrapped env.

    The perturbed action has the shape and dtype of ``action_space``. It is not clipped: a mix of
    an in-bounds action stays in bounds, gaussian noise may leave them (the env decides).

    Args:
        env: the env to wrap; its ``action_space`` must be a float ``Box``.
        level: noise level ``n``: in ``[0, 1]`` for ``"mix"``, ``>= 0`` for the other modes.
        mode: ``"mix"`` (``(1 - n) * action + n * action_space sample``), ``"gaussian"``
            (``action + n * std * N(0, I)``), ``"ou"`` or ``"outliers"``: see
            :class:`ObservationNoise` and :mod:`sb3_decil.wrappers`.
        std: per-dim scale of shape ``action_space.shape`` in raw action units, used by every
            mode but mix (default ones); a ValueError in mix mode.
        time_constant, outlier_rate, outlier_scale: as for :class:`ObservationNoise`.
    """

    _SEED_SALT = 0x616374  # "act"
    _WHAT = "action"

    def _noise_space(self) -> gym.Space:
        return self.env.action_space

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        return self.env.step(self.perturb(action))
