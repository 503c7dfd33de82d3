"""DeCIL: Denoising-based Contractive Imitation Learning.

Two networks trained together from expert transitions (x_t, a_t, x_{t+1}):

- a dynamics model ``f``: x_t -> x_{t+1} (``variant="joint"``: x_t -> [a_t, x_{t+1}]);
- a denoiser ``d``: [x_t, y + sigma * N(0, I)] -> [a_t, x_{t+1}], where y is f's target
  (x_{t+1}, or [a_t, x_{t+1}] for the joint variant), trained to recover the clean next state
  and the expert action from a corrupted one.

At run time the action is ``d([x, f(x)])[:act_dim]``. The denoiser maps predicted next states
back towards the demonstrations, which contracts errors (paper Sec. III). Everything is in
normalized units; the noise is redrawn every batch.

With a Discrete action space (``variant="state_only"`` only), d's action block is one logit
per action, trained with cross-entropy in place of the action MSE; f and d's state block are
unchanged, so d still denoises the next state.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
from gymnasium import spaces

from sb3_decil.data.batch import TransitionBatch, WindowedTransitionBatch, window_rows
from sb3_decil.data.demos import Demos
from sb3_decil.data.noise import SensorNoiseRange, noisy_windows
from sb3_decil.deploy import GraphLayout, StateArray
from sb3_decil.errors import HyperparameterError
from sb3_decil.nn import SkipSumMLP, column_mean_std
from sb3_decil.policies.base import ImitationPolicy
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter

VARIANTS = ("state_only", "joint")
UNITS = ("normalized", "raw")
RESIDUALS = ("next_state", "state", "none")
INFERENCE_MODES = ("one_step", "filter", "adaptive_filter")
"""The run-time modes ``inference`` takes (see :class:`DeCILHyperparameters`)."""
FILTER_MODES = ("filter", "adaptive_filter")
ROBUST_SETTINGS: dict[str, Any] = {"inference": "adaptive_filter"}
"""The settings :meth:`DeCIL.robust` adds to the defaults (the sensor-noise guide says how they
were chosen)."""
ADAPTIVE_STATE = ("estimate", "previous", "before", "noise_var", "mismatch_var", "steps")
"""The arrays of ``"adaptive_filter"``'s ``state``, named as in
:meth:`DeCIL.adaptive_filter_step`'s memory (x_hat first, in raw units)."""
ADAPTIVE_NONNEGATIVE = frozenset({"noise_var", "mismatch_var", "steps"})
"""Those of its arrays that are variances or counts (a negative value is refused)."""
NOISE_MEMORY = 50
"""Steps over which ``"adaptive_filter"`` averages its noise statistics (a running mean over
an episode's first 50 updates, an exponential one with rate 1/50 after)."""


@dataclass(frozen=True)
class DeCILHyperparameters(Hyperparameters):
    """The shared settings, plus:

    Attributes:
        variant: ``"state_only"`` (the paper's formulation and the authors' MetaWorld code:
            f predicts x_{t+1}, d sees a noisy x_{t+1}) or ``"joint"`` (what the authors ran on
            Intersection: f predicts [a_t, x_{t+1}], d also sees a noisy action).
        noise_std: sigma of the Gaussian added to the next state, in normalized units, times
            each target dim's std in normalized units (~1; 0 on dims constant in the demos).
            Default 0.2.
        noise_std_max: when set, each training row draws its sigma log-uniformly from
            [noise_std, noise_std_max], so that d denoises a range of noise levels. Default
            None.
        action_noise_std: sigma for the noisy action of the joint variant (None: noise_std).
        context_noise_std: sigma of Gaussian noise on d's context x_t during training (same
            units as noise_std); at run time in ``"filter"`` mode the context is an estimate.
            Default 0.
        action_loss_weight: w in d's loss ``(1 - w) * MSE_state + w * MSE_action``, each MSE a
            mean over its own dims (for Discrete actions MSE_action is the cross-entropy of
            d's logits). Default 0.5.
        residual: what d's state output adds its correction to: ``"next_state"`` (the corrupted
            next state, the paper's residual view x = y - eps(x, y)), ``"state"`` (d's context
            x_t: the correction is the step x_{t+1} - x_t) or ``"none"`` (direct output; the
            authors' code). Default ``"state"``. Checkpoints storing True / False (before
            0.2) mean "next_state" / "none".
        inference: ``"one_step"`` (the paper: a_t = d(o_t, f(o_t)) on the current
            observation), ``"filter"`` (d as a learned state filter: x_hat_t =
            d_state(x_hat_{t-1}, o_t), x_hat_0 = o_0, then a_t = d(x_hat_t, f(x_hat_t)); the
            estimate travels in ``predict``'s ``state`` as ``(x_hat,)``, (n_envs, obs_dim) in
            raw units, and restarts at ``episode_start``) or ``"adaptive_filter"`` (the filter
            with a per-dim gain from the noise it measures: x_hat_t = o_t + g_t * (
            d_state(x_hat_{t-1}, o_t) - o_t) that is ~0 without noise (the one-step policy); see
            :meth:`DeCIL.adaptive_filter_step`).
        unroll: None (default), or a filter mode (``"filter"`` or ``"adaptive_filter"``) to
            also train d through that recursion as it runs: on windows of ``unroll_window``
            consecutive demo states seen through sensor noise (one std per window, log-uniform
            in [unroll_noise_std, unroll_noise_std_max] in normalized units, i.e. multiples of
            each dim's demo std, and 0 with probability ``unroll_clean_fraction``), the
            recursion started at each window's first observation; the loss (1 - w) * MSE of
            the estimates against the clean states + w * the action loss of d(x_hat_t,
            f(x_hat_t)) at the window's last step is added to the usual one, backpropagated
            through the whole window (truncated BPTT). Defaults 8, 0.1, 4.0 and 0.2.
    """

    variant: str = hyperparameter("state_only", choices=VARIANTS)
    noise_std: float = hyperparameter(0.2, low=0.0)
    noise_std_max: float | None = hyperparameter(None, low=0.0, low_inclusive=False)
    action_noise_std: float | None = hyperparameter(None, low=0.0)
    context_noise_std: float = hyperparameter(0.0, low=0.0)
    action_loss_weight: float = hyperparameter(0.5, low=0.0, high=1.0)
    residual: str = hyperparameter(
        "state", choices=RESIDUALS, legacy={True: "next_state", False: "none"}
    )
    inference: str = hyperparameter("one_step", choices=INFERENCE_MODES)
    unroll: str | None = hyperparameter(None, choices=FILTER_MODES)
    unroll_window: int = hyperparameter(8, low=2, high=1_000)
    unroll_noise_std: float = hyperparameter(0.1, low=0.0, low_inclusive=False)
    unroll_noise_std_max: float = hyperparameter(4.0, low=0.0, low_inclusive=False)
    unroll_clean_fraction: float = hyperparameter(0.2, low=0.0, high=1.0)

    def check(self) -> None:
        if self.noise_std_max is not None and not self.noise_std_max >= self.noise_std > 0:
            raise HyperparameterError(
                f"noise_std_max needs 0 < noise_std <= noise_std_max, got noise_std="
                f"{self.noise_std}, noise_std_max={self.noise_std_max}"
            )
        if self.unroll_noise_std_max < self.unroll_noise_std:
            raise HyperparameterError(
                f"unroll_noise_std_max needs unroll_noise_std <= unroll_noise_std_max, got "
                f"{self.unroll_noise_std} and {self.unroll_noise_std_max}"
            )


SQUARE_LIMIT = 1e18
"""``"adaptive_filter"`` clamps the differences it squares to this magnitude (normalized units),
so its variances stay finite in float32 (their square, 1e36, is below its 3.4e38) for any
finite observation."""


def _bounded_square(difference: torch.Tensor) -> torch.Tensor:
    return difference.clamp(-SQUARE_LIMIT, SQUARE_LIMIT).square()


class DeCIL(ImitationPolicy):
    """DeCIL policy (a Stable-Baselines3 ``BasePolicy``); hyperparameters in
    :class:`~sb3_decil.policies.decil.DeCILHyperparameters`. With ``inference="filter"`` or
    ``"adaptive_filter"`` it is a recurrent policy in SB3's sense: pass ``predict``'s returned
    ``state`` back, with ``episode_start``."""

    Hyperparameters = DeCILHyperparameters
    supports_discrete_actions = True
    # the settings' types, for the attributes that read them
    variant: str
    noise_std: float
    noise_std_max: float | None
    action_noise_std: float | None
    context_noise_std: float
    action_loss_weight: float
    residual: str
    inference: str
    unroll: str | None
    unroll_window: int
    unroll_noise_std: float
    unroll_noise_std_max: float
    unroll_clean_fraction: float
    # buffers (_build)
    target_noise_std: torch.Tensor
    state_spread: torch.Tensor

    @classmethod
    def robust(
        cls, observation_space: spaces.Space, action_space: spaces.Space, **overrides: Any
    ) -> DeCIL:
        """A DeCIL with the recommended settings for sensor noise, :data:`ROBUST_SETTINGS`, on
        top of the defaults; ``overrides`` (any constructor keyword, ``device`` included) win."""
        return cls(observation_space, action_space, **{**ROBUST_SETTINGS, **overrides})

    @property
    def _target_dim(self) -> int:
        """Dim of f's output y: x_{t+1}, or [a_t, x_{t+1}] for the joint variant."""
        return self.obs_dim + (self.act_dim if self.variant == "joint" else 0)

    def _build(self) -> None:
        if self.discrete_actions and self.variant == "joint":
            raise HyperparameterError(
                f"variant='joint' needs a Box action space, got {self.action_space}: its "
                "dynamics model predicts the action and its denoiser takes a noisy one, and a "
                "Discrete action is a class index, not a vector to add noise to; use "
                "variant='state_only' (the default) with Discrete actions"
            )
        self.dynamics = SkipSumMLP(self.obs_dim, self._target_dim, self.hidden_dim, self.n_layers)
        self.denoiser = SkipSumMLP(
            self.obs_dim + self._target_dim,
            self.act_dim + self.obs_dim,
            self.hidden_dim,
            self.n_layers,
        )
        self.register_buffer("target_noise_std", torch.zeros(self._target_dim))
        # each dim's spread of x_t, the unit of context noise (set per training run, not saved)
        self.register_buffer("state_spread", torch.ones(self.obs_dim), persistent=False)

    def _target(self, batch: TransitionBatch) -> torch.Tensor:
        if self.variant == "joint":
            return torch.cat([batch.act, batch.next_obs], dim=1)
        return batch.next_obs

    def _prepare(self, train_data: TransitionBatch) -> None:
        """Per-dim noise std: sigma times the std of each target dim in normalized units."""
        spread = column_mean_std(self._target(train_data))[1].float()
        sigma = torch.full_like(spread, self.noise_std)
        if self.variant == "joint":
            sigma[: self.act_dim] = (
                self.noise_std if self.action_noise_std is None else self.action_noise_std
            )
        self.target_noise_std.copy_(sigma * spread)
        self.state_spread.copy_(column_mean_std(train_data.obs)[1])

    def to_batch(self, demos: Demos) -> TransitionBatch:
        """The base class's batch; with ``unroll`` set, a
        :class:`~sb3_decil.data.batch.WindowedTransitionBatch` that also holds each transition's
        window of ``unroll_window`` states."""
        batch = cast(TransitionBatch, super().to_batch(demos))
        if self.unroll is None:
            return batch
        rows, pad = window_rows(demos.episode_index, self.unroll_window)
        fields = {field.name: getattr(batch, field.name) for field in dataclasses.fields(batch)}
        return WindowedTransitionBatch(
            **fields,
            windows=batch.obs[torch.as_tensor(rows, device=batch.device)],
            window_pad=torch.as_tensor(pad, device=batch.device),
        )

    def _weighted_loss(self, output: torch.Tensor, batch: TransitionBatch) -> torch.Tensor:
        """w * the action block's loss (MSE over [:act_dim], or the cross-entropy of its logits
        for Discrete actions) + (1 - w) * MSE over the next-state block
        (:meth:`TransitionBatch.joint_mse`)."""
        return batch.joint_mse(output, self.action_loss_weight)[0]

    def _noise_scale(
        self, n: int, generator: torch.Generator, device: torch.device
    ) -> torch.Tensor:
        """(n, 1) per-row factor on ``target_noise_std``: 1, or sigma / noise_std with sigma
        log-uniform in [noise_std, noise_std_max]."""
        if self.noise_std_max is None:
            return torch.ones(n, 1, device=device)
        u = torch.rand(n, 1, generator=generator, device=device)
        return (self.noise_std_max / self.noise_std) ** u

    def compute_loss(
        self, batch: TransitionBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        target = self._target(batch)
        predicted = self.dynamics(batch.obs)
        if self.variant == "joint":
            dynamics_loss = self._weighted_loss(predicted, batch)
        else:
            dynamics_loss = batch.next_state_mse(predicted)
        denoised = self._denoise(*self.corrupt(batch, target, generator))
        denoiser_loss = self._weighted_loss(denoised, batch)
        parts = {"dynamics_loss": dynamics_loss, "denoiser_loss": denoiser_loss}
        loss = dynamics_loss + denoiser_loss
        if self.unroll is not None:
            parts["unrolled_loss"] = self.unrolled_loss(batch, generator)
            loss = loss + parts["unrolled_loss"]
        return loss, {"loss": loss, **parts}

    def unrolled_loss(self, batch: TransitionBatch, generator: torch.Generator) -> torch.Tensor:
        """The ``unroll`` loss of a :class:`~sb3_decil.data.batch.WindowedTransitionBatch` (see
        :class:`DeCILHyperparameters`), its sensor noise drawn from ``generator``. Positions
        that repeat an episode's first state restart the recursion and are left out of the
        state MSE."""
        mode = self.unroll
        if mode is None:
            raise HyperparameterError(
                "unrolled_loss trains through a filter recursion: build the policy with "
                "unroll='filter' or unroll='adaptive_filter'"
            )
        if (
            not isinstance(batch, WindowedTransitionBatch)
            or batch.windows is None
            or batch.window_pad is None
        ):
            raise HyperparameterError(
                f"unroll={self.unroll!r} trains on windows of demo episodes: build the batch "
                f"with {type(self).__name__}.to_batch(demos) (learn_from_demos does), got a "
                f"{type(batch).__name__}"
            )
        states, pad = batch.windows, batch.window_pad
        noise = SensorNoiseRange(
            self.unroll_noise_std, self.unroll_noise_std_max, self.unroll_clean_fraction
        )
        observed = noisy_windows(noise, states, pad, generator)
        memory = self.fresh_memory(observed[:, 0], mode)
        errors = []
        for k in range(1, states.shape[1]):
            obs = observed[:, k]
            updated = self.update_memory(memory, obs, mode)
            memory = restart_memory(pad >= k, self.fresh_memory(obs, mode), updated)
            errors.append((memory[0] - states[:, k]).square().mean(dim=-1))
        positions = torch.arange(1, states.shape[1], device=states.device)
        weight = (positions[None] > pad[:, None]).to(states.dtype)
        state_mse = (torch.stack(errors, dim=1) * weight).sum() / weight.sum().clamp(min=1.0)
        action_loss = batch.action_loss(self._act(memory[0]))
        return (1 - self.action_loss_weight) * state_mse + self.action_loss_weight * action_loss

    def corrupt(
        self, batch: TransitionBatch, target: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """d's training inputs: (context x_t, with context noise when set; target + noise), the
        noise drawn from ``generator``."""
        device = target.device
        noise = torch.randn(target.shape, generator=generator, device=device)
        scale = self._noise_scale(len(target), generator, device) * self.target_noise_std
        context = batch.obs
        if self.context_noise_std > 0:
            context_noise = torch.randn(context.shape, generator=generator, device=device)
            context = context + context_noise * self.context_noise_std * self.state_spread
        return context, target + noise * scale

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        # the action block of _denoise, without the state block's residual (not needed here)
        return self.denoiser(torch.cat([obs, self.dynamics(obs)], dim=1))[:, : self.act_dim]

    def _denoise(self, obs: torch.Tensor, corrupted: torch.Tensor) -> torch.Tensor:
        """d: (B, obs_dim) x_t and (B, target_dim) corrupted y -> (B, act_dim + obs_dim)
        [a_t, x_{t+1}]; the state block adds d's correction to what ``residual`` names."""
        return self.add_residual(self.denoiser(torch.cat([obs, corrupted], dim=-1)), obs, corrupted)

    def add_residual(
        self, out: torch.Tensor, obs: torch.Tensor, corrupted: torch.Tensor
    ) -> torch.Tensor:
        """The denoiser's raw ``out`` (..., act_dim + obs_dim) with ``residual``'s base added
        to its state block: x_t (``obs``), the corrupted next state (last obs_dim of
        ``corrupted``) or nothing; any leading dims."""
        base = self._residual_base(obs, corrupted)
        if base is None:
            return out
        return torch.cat([out[..., : self.act_dim], out[..., self.act_dim :] + base], dim=-1)

    def _residual_base(self, obs: torch.Tensor, corrupted: torch.Tensor) -> torch.Tensor | None:
        """What d's state block adds its correction to (:meth:`add_residual`), None for
        ``residual="none"``."""
        if self.residual == "none":
            return None
        return corrupted[..., -self.obs_dim :] if self.residual == "next_state" else obs

    def filter_step(self, estimate: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """One filter update in normalized units: previous estimate x_hat_{t-1} (B, obs_dim)
        and observation o_t (B, obs_dim) -> x_hat_t = d_state(x_hat_{t-1}, o_t)."""
        corrupted = obs
        if self.variant == "joint":
            corrupted = torch.cat([self.dynamics(estimate)[:, : self.act_dim], obs], dim=1)
        # _denoise's state block alone (its action block and the cat are not needed here)
        state = self.denoiser(torch.cat([estimate, corrupted], dim=-1))[:, self.act_dim :]
        base = self._residual_base(estimate, corrupted)
        return state if base is None else state + base

    def set_inference(self, inference: str) -> None:
        """Switch a policy's run-time mode (one of :data:`INFERENCE_MODES`); the same trained
        networks serve every mode and ``save`` records the new one. Raises
        HyperparameterError for an unknown mode."""
        settings = cast(DeCILHyperparameters, self.hyperparameters)
        self._hyperparameters = dataclasses.replace(settings, inference=inference)

    def adaptive_filter_step(
        self, memory: tuple[torch.Tensor, ...], obs: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """One ``"adaptive_filter"`` update, all in normalized units: ``memory`` = (x_hat_{t-1},
        o_{t-1}, o_{t-2}, noise_var, mismatch_var) (B, obs_dim) each and steps (B,) since the
        episode began, and o_t (B, obs_dim) -> the same at t.

        Per dim: noise_var estimates the sensor noise's variance from the observations' second
        difference (i.i.d. noise of variance R gives o_t - 2 o_{t-1} + o_{t-2} variance 6 R; a
        smooth true state adds little); mismatch_var is the mean of (d_state - o_t)^2, which
        is R plus d's own error variance P when both are independent. The gain g = R / (R + P)
        = noise_var / mismatch_var, in [0, 1], weights d's estimate against o_t as a Kalman
        gain would: o_t where there is no noise or d strays, d where d agrees with o_t up to
        the noise.
        """
        estimate, previous, before, noise_var, mismatch_var, steps = memory
        steps = steps + 1
        innovation = self.filter_step(estimate, obs) - obs
        # each running mean's rate, 1 / its sample count clamped to [1 / NOISE_MEMORY, 1], or 0
        # before its first sample: the mismatch has `steps` samples, the second difference
        # (it needs o_{t-2}) one fewer
        counts = torch.stack([steps, steps - 1], dim=1)
        rates = counts.clamp(max=1.0) / counts.clamp(min=1.0, max=NOISE_MEMORY)
        mismatch_var = mismatch_var + rates[:, :1] * (_bounded_square(innovation) - mismatch_var)
        curvature = torch.add(obs, previous, alpha=-2).add_(before)  # o_t - 2 o_{t-1} + o_{t-2}
        noise_var = noise_var + rates[:, 1:] * (_bounded_square(curvature) / 6 - noise_var)
        gain = torch.clamp(noise_var / mismatch_var.clamp(min=1e-12), max=1.0)
        estimate = obs + gain * innovation
        return estimate, obs, previous, noise_var, mismatch_var, steps

    def fresh_memory(self, obs: torch.Tensor, mode: str) -> tuple[torch.Tensor, ...]:
        """A filter's memory at an episode's first observation o_0 (B, obs_dim), normalized:
        ``(x_hat_0 = o_0,)`` for ``"filter"``; for ``"adaptive_filter"`` also o_{-1} = o_{-2}
        = o_0, zero variances and zero steps (:meth:`adaptive_filter_step`)."""
        if mode == "filter":
            return (obs,)
        zeros = torch.zeros_like(obs)
        return obs, obs, obs, zeros, zeros, zeros[:, 0]

    def update_memory(
        self, memory: tuple[torch.Tensor, ...], obs: torch.Tensor, mode: str
    ) -> tuple[torch.Tensor, ...]:
        """One step of filter ``mode`` from ``memory`` (:meth:`fresh_memory`'s layout) on the
        observation o_t (B, obs_dim), normalized units."""
        if mode == "adaptive_filter":
            return self.adaptive_filter_step(memory, obs)
        return (self.filter_step(memory[0], obs),)

    def _state_layout(self) -> tuple[StateArray, ...]:
        """The arrays of the filter modes' ``state`` (none for ``"one_step"``)."""
        return state_layout(self.inference, self.obs_dim)

    def _predict_with_state(
        self,
        observation: torch.Tensor,
        state: tuple[np.ndarray, ...] | None,
        episode_start: np.ndarray | None,
        deterministic: bool,
    ) -> tuple[torch.Tensor, tuple[np.ndarray, ...] | None]:
        """The filter modes' ``state``: ``(x_hat,)`` (n_envs, obs_dim), raw units, for
        ``"filter"``; for ``"adaptive_filter"`` x_hat (raw units) followed by the rest of
        :meth:`adaptive_filter_step`'s memory (normalized units, steps (n_envs,))."""
        if self.inference == "one_step":
            return self._predict(observation, deterministic), state
        layout = state_layout(self.inference, self.obs_dim)
        previous, starts = self._recurrent_inputs(state, episode_start, len(observation), layout)
        output, memory = self._filter_update(observation, previous, starts)
        actions = self.actions_from_output(output, deterministic)
        on_cpu = observation.device.type == "cpu"
        return actions, tuple((array if on_cpu else array.cpu()).numpy() for array in memory)

    def _filter_update(
        self,
        observation: torch.Tensor,
        previous: tuple[torch.Tensor, ...] | None,
        starts: torch.Tensor | None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """One step of a filter mode: raw observations (B, obs_dim), the previous state as
        tensors (None: every env starts) and ``starts`` (B,) bool (None: no env starts) -> (d's action output at the
        new estimate, as :meth:`_act`'s; the new state, laid out as ``predict``'s)."""
        obs = self.obs_normalizer(observation)
        if previous is None:
            memory = self.fresh_memory(obs, self.inference)
        else:
            previous = (self.obs_normalizer(previous[0]), *previous[1:])
            memory = self.update_memory(previous, obs, self.inference)
            if starts is not None:
                memory = restart_memory(starts, self.fresh_memory(obs, self.inference), memory)
        estimate = memory[0]
        return self._act(estimate), (self.obs_normalizer.unnormalize(estimate), *memory[1:])

    def _export_layout(self) -> GraphLayout:
        return GraphLayout(state=self._state_layout())

    def _export_step(
        self,
        observation: torch.Tensor,
        state: tuple[torch.Tensor, ...],
        episode_start: torch.Tensor | None,
        noise: torch.Tensor | None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        if self.inference == "one_step":
            return super()._export_step(observation, state, episode_start, noise)
        return self._filter_update(observation, state, episode_start)

    def denoise(
        self,
        observations: np.ndarray,
        next_observations: np.ndarray,
        actions: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run the denoiser on (possibly corrupted) next states, in raw units.

        Args:
            observations: (B, obs_dim) the states x_t.
            next_observations: (B, obs_dim) candidate next states, e.g. x_{t+1} + noise.
            actions: (B, act_dim) candidate actions, joint variant only (default: f's).
        Returns:
            (actions (B, act_dim), next_observations (B, obs_dim)) recovered by d; for a
            Discrete action space the actions are (B,) int64, the argmax of d's logits.
        """
        obs, _ = self._check_observation(observations)
        next_obs, _ = self._check_observation(next_observations)
        if len(obs) != len(next_obs):
            raise ValueError(f"got {len(obs)} observations but {len(next_obs)} next_observations")
        if actions is not None:
            if self.variant != "joint":
                raise ValueError("actions are denoised by the joint variant only")
            actions = np.asarray(actions, dtype=np.float32)
            if actions.shape != (len(obs), self.act_dim):
                raise ValueError(
                    f"actions must have shape {(len(obs), self.act_dim)}, got {actions.shape}"
                )
            if not np.all(np.isfinite(actions)):
                raise ValueError("actions must be finite, got NaN or inf")
        with torch.no_grad():
            x = self.obs_normalizer(torch.as_tensor(obs, device=self.device))
            y = self.obs_normalizer(torch.as_tensor(next_obs, device=self.device))
            if self.variant == "joint":
                if actions is None:
                    a = self.dynamics(x)[:, : self.act_dim]
                else:
                    a = self.action_normalizer(torch.as_tensor(actions, device=self.device))
                y = torch.cat([a, y], dim=1)
            out = self._denoise(x, y)
            act = self.actions_from_output(out[:, : self.act_dim], deterministic=True)
            state = self.obs_normalizer.unnormalize(out[:, self.act_dim :])
        return act.cpu().numpy(), state.cpu().numpy()

    def next_state_maps(
        self, units: str = "normalized"
    ) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray, np.ndarray], np.ndarray]]:
        """f and d's next-state output as NumPy functions, e.g. to measure contraction
        (:func:`sb3_decil.contraction.decil_sensitivity_ratio`); they change nothing.

        Returns ``(f, d)``: ``f(states)`` maps (N, obs_dim) states to f's predicted next states
        (N, obs_dim); ``d(states, next_states)`` maps states and candidate next states (both
        (N, obs_dim)) to d's denoised next states (N, obs_dim), the joint variant's action
        input being f's action at ``states`` (as at run time). ``units``: ``"normalized"``
        (default; what the networks see) or ``"raw"`` (observation units), for inputs and
        outputs alike.
        """
        if units not in UNITS:
            raise ValueError(f"units must be one of {UNITS}, got {units!r}")
        raw = units == "raw"

        def to_input(array: np.ndarray) -> torch.Tensor:
            tensor = torch.as_tensor(np.asarray(array, np.float32), device=self.device)
            return self.obs_normalizer(tensor) if raw else tensor

        def to_output(tensor: torch.Tensor) -> np.ndarray:
            return (self.obs_normalizer.unnormalize(tensor) if raw else tensor).cpu().numpy()

        def dynamics(states: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return to_output(self.dynamics(to_input(states))[:, -self.obs_dim :])

        def denoiser(states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                x, y = to_input(states), to_input(next_states)
                if self.variant == "joint":
                    y = torch.cat([self.dynamics(x)[:, : self.act_dim], y], dim=1)
                return to_output(self._denoise(x, y)[:, self.act_dim :])

        return dynamics, denoiser


@functools.cache
def state_layout(inference: str, obs_dim: int) -> tuple[StateArray, ...]:
    """The arrays of ``predict``'s ``state`` in inference mode ``inference`` (none for
    ``"one_step"``)."""
    if inference == "one_step":
        return ()
    if inference == "filter":
        return (StateArray("estimate", (obs_dim,)),)
    return tuple(
        StateArray(
            name, () if name == "steps" else (obs_dim,), nonnegative=name in ADAPTIVE_NONNEGATIVE
        )
        for name in ADAPTIVE_STATE
    )


def restart_memory(
    starts: torch.Tensor, fresh: tuple[torch.Tensor, ...], updated: tuple[torch.Tensor, ...]
) -> tuple[torch.Tensor, ...]:
    """Filter memories row by row: ``fresh`` where ``starts`` (B,) bool, else ``updated``."""
    return tuple(
        torch.where(starts.view(-1, *[1] * (new.dim() - 1)), start, new)
        for start, new in zip(fresh, updated, strict=True)
    )
