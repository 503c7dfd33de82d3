"""Diffusion policy (Chi et al. 2023, low-dim variant): a DDPM over the expert action.

Training: the clean sample y (the normalized action, or ``[a_t, x_{t+1}]`` with
``diffuse_next_state``) is noised to ``y_t = sqrt(abar_t) y + sqrt(1 - abar_t) eps`` with
t ~ U{0..T-1}, and a denoiser ``eps_theta([y_t, x_t, emb(t)])`` regresses eps (MSE). Unlike the
authors' code, the timestep embedding does reach the network and the cosine
schedule ends at abar_{T-1} ~ 1e-7, so the forward process does reach N(0, I).

Inference: deterministic DDIM (eta = 0) over ``n_inference_steps`` evenly spaced ("trailing")
timesteps starting at T-1, from Gaussian noise. ``predict(deterministic=True)`` starts from one
fixed noise vector (the same for every observation, every call, and after save/load);
``deterministic=False`` draws fresh noise from torch's global RNG each call (``torch.manual_seed``
makes it reproducible).

Clipping: at every DDIM step the predicted clean sample is clamped, per dim and in normalized
units, to the demos' range widened by ``clip_margin`` times its span on each side (for action
dims, also to the action space's bounds), and the noise estimate is recomputed from the clamped
sample. At high noise an eps-prediction's implied clean sample is amplified by
1 / sqrt(abar_t) (~2000 at t = T-1), so without this clamp the first steps are unstable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn

from sb3_decil.data.batch import TransitionBatch
from sb3_decil.deploy import GraphLayout
from sb3_decil.errors import HyperparameterError
from sb3_decil.nn import SkipSumMLP
from sb3_decil.policies.base import ImitationPolicy
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter

DETERMINISTIC_NOISE_SEED = 0
"""Seed of the fixed initial noise used by ``predict(deterministic=True)``."""
MAX_INFERENCE_STEPS = 1000
"""Most DDIM steps per ``predict`` (one denoiser pass each; DDIM needs 10 to 100)."""


def cosine_alpha_bar(n_steps: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """Cumulative products abar_t, t = 0..n_steps-1, of the cosine schedule (Nichol & Dhariwal
    2021; betas capped at ``max_beta``), float64."""
    steps = torch.arange(n_steps + 1, dtype=torch.float64, device="cpu") / n_steps
    f = torch.cos((steps + s) / (1 + s) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=max_beta)
    return torch.cumprod(1 - betas, dim=0)


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Transformer-style features of timesteps t (B,) -> (B, dim): [sin(t w_i), cos(t w_i)]."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half
    )
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.sin(args), torch.cos(args)], dim=1)
    return F.pad(emb, (0, dim - 2 * half))


@dataclass(frozen=True)
class DiffusionPolicyHyperparameters(Hyperparameters):
    """The shared settings, plus:

    Attributes:
        n_diffusion_steps: T, the training steps of the cosine noise schedule.
        n_inference_steps: DDIM steps per ``predict`` (1..T).
        diffuse_next_state: diffuse ``[a_t, x_{t+1}]`` jointly, as the authors did; the action
            is the first act_dim entries of the sample.
        time_embedding_dim: width of the sinusoidal features and of the learned embedding of t
            (a 2-layer SiLU MLP) that is concatenated to the denoiser's input.
        clip_margin: the predicted clean sample is clamped to the demos' per-dim range widened
            by this fraction of its span (and to the action bounds); None disables clamping.
    """

    n_diffusion_steps: int = hyperparameter(100, low=2, high=100_000)
    n_inference_steps: int = hyperparameter(10, low=1, high=MAX_INFERENCE_STEPS)
    diffuse_next_state: bool = hyperparameter(False)
    time_embedding_dim: int = hyperparameter(32, low=2, high=65_536)
    clip_margin: float | None = hyperparameter(0.1, low=0.0)

    def check(self) -> None:
        if self.n_inference_steps > self.n_diffusion_steps:
            raise HyperparameterError(
                f"n_inference_steps must be in [1, {self.n_diffusion_steps}], "
                f"got {self.n_inference_steps}"
            )


class DiffusionPolicy(ImitationPolicy):
    """Diffusion policy with a DDPM noise-prediction loss and a DDIM sampler (module
    docstring); hyperparameters in
    :class:`~sb3_decil.policies.diffusion.DiffusionPolicyHyperparameters`."""

    Hyperparameters = DiffusionPolicyHyperparameters
    action_space: spaces.Box  # (no Discrete actions)
    # the settings' types, for the attributes that read them
    n_diffusion_steps: int
    n_inference_steps: int
    diffuse_next_state: bool
    time_embedding_dim: int
    clip_margin: float | None
    # buffers (_build)
    alpha_bar: torch.Tensor
    fixed_noise: torch.Tensor
    sample_low: torch.Tensor
    sample_high: torch.Tensor

    @property
    def sample_dim(self) -> int:
        """Dim of the diffused vector, act_dim plus obs_dim with ``diffuse_next_state``."""
        return self.act_dim + (self.obs_dim if self.diffuse_next_state else 0)

    def _build(self) -> None:
        e = self.time_embedding_dim
        self.time_mlp = nn.Sequential(nn.Linear(e, 2 * e), nn.SiLU(), nn.Linear(2 * e, e))
        self.denoiser = SkipSumMLP(
            self.sample_dim + self.obs_dim + e, self.sample_dim, self.hidden_dim, self.n_layers
        )
        alpha_bar = cosine_alpha_bar(self.n_diffusion_steps)
        self.register_buffer("alpha_bar", alpha_bar.float(), persistent=False)
        # Trailing spacing: the first DDIM step is at t = T-1, where the noise is ~N(0, I).
        n, steps = self.n_inference_steps, self.n_diffusion_steps
        self._inference_timesteps = [round(steps - i * steps / n) - 1 for i in range(n)]
        self._inference_alpha_bar = [float(alpha_bar[t]) for t in self._inference_timesteps]
        fixed = torch.Generator().manual_seed(DETERMINISTIC_NOISE_SEED)
        noise = torch.randn(self.sample_dim, generator=fixed, device="cpu")
        self.register_buffer("fixed_noise", noise, persistent=False)
        # Clamp range of the predicted clean sample, set from the demos in _prepare.
        self.register_buffer("sample_low", torch.full((self.sample_dim,), -math.inf))
        self.register_buffer("sample_high", torch.full((self.sample_dim,), math.inf))

    def entries_allowed_infinite(self) -> frozenset[str]:
        """The clamp range stays +-inf without ``clip_margin``."""
        return frozenset({"sample_low", "sample_high"})

    def loaded_state_problem(self) -> str | None:
        """The clamp range must be one: sample_low <= sample_high, neither infinite on the
        wrong side (what ``_prepare`` writes)."""
        low, high = self.sample_low, self.sample_high
        if bool((low > high).any()) or bool((low == math.inf).any() | (high == -math.inf).any()):
            return "the clamp range (sample_low, sample_high) is inverted in some dim"
        return None

    def _target(self, batch: TransitionBatch) -> torch.Tensor:
        if self.diffuse_next_state:
            return torch.cat([batch.act, batch.next_obs], dim=1)
        return batch.act

    def _prepare(self, train_data: TransitionBatch) -> None:
        if self.clip_margin is None:
            return
        target = self._target(train_data)
        low, high = target.min(dim=0).values, target.max(dim=0).values
        pad = self.clip_margin * (high - low)
        low, high = low - pad, high + pad
        act_low = self.action_normalizer(
            torch.as_tensor(self.action_space.low, dtype=torch.float32, device=self.device)
        )
        act_high = self.action_normalizer(
            torch.as_tensor(self.action_space.high, dtype=torch.float32, device=self.device)
        )
        low[: self.act_dim] = torch.maximum(low[: self.act_dim], act_low)
        high[: self.act_dim] = torch.minimum(high[: self.act_dim], act_high)
        self.sample_low.copy_(low)
        self.sample_high.copy_(torch.maximum(high, low))

    def predict_noise(
        self, noisy: torch.Tensor, obs: torch.Tensor, t: torch.Tensor
    ) -> torch.Tensor:
        """eps_theta: noisy samples (B, sample_dim), normalized obs (B, obs_dim) and integer
        timesteps t (B,) -> predicted noise (B, sample_dim)."""
        emb = self.time_mlp(sinusoidal_embedding(t, self.time_embedding_dim))
        return self.denoiser(torch.cat([noisy, obs, emb], dim=1))

    def compute_loss(
        self, batch: TransitionBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        clean = self._target(batch)
        n, device = clean.shape[0], clean.device
        t = torch.randint(0, self.n_diffusion_steps, (n,), generator=generator, device=device)
        noise = torch.randn(clean.shape, generator=generator, device=device)
        alpha_bar = self.alpha_bar[t][:, None]
        noisy = alpha_bar.sqrt() * clean + (1 - alpha_bar).sqrt() * noise
        squared = (self.predict_noise(noisy, batch.obs, t) - noise).square()
        if self.diffuse_next_state and batch.action_executed is not None:
            # A next state the labelled action did not reach is no target: action dims only.
            weight = torch.ones_like(squared)
            weight[:, self.act_dim :] = batch.action_executed[:, None].to(squared.dtype)
            loss = (squared * weight).sum() / weight.sum()
        else:
            loss = squared.mean()
        return loss, {"loss": loss}

    def sample(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """DDIM (eta = 0) from initial noise (B, sample_dim), conditioned on normalized obs
        (B, obs_dim) -> clean normalized samples (B, sample_dim); deterministic given noise."""
        x = noise
        steps = list(zip(self._inference_timesteps, self._inference_alpha_bar, strict=True))
        for i, (t, alpha_bar) in enumerate(steps):
            alpha_bar_prev = steps[i + 1][1] if i + 1 < len(steps) else 1.0
            timesteps = torch.full((x.shape[0],), t, dtype=torch.long, device=x.device)
            eps = self.predict_noise(x, obs, timesteps)
            clean = (x - math.sqrt(1 - alpha_bar) * eps) / math.sqrt(alpha_bar)
            if self.clip_margin is not None:
                clean = torch.clamp(clean, self.sample_low, self.sample_high)
                eps = (x - math.sqrt(alpha_bar) * clean) / math.sqrt(1 - alpha_bar)
            x = math.sqrt(alpha_bar_prev) * clean + math.sqrt(1 - alpha_bar_prev) * eps
        return x

    def _sample_actions(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        shape = (obs.shape[0], self.sample_dim)
        if deterministic:
            noise = self.fixed_noise.expand(shape)
        else:
            noise = torch.randn(shape, device=obs.device)
        return self.sample(obs, noise)[:, : self.act_dim]

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        return self._sample_actions(obs, deterministic=True)

    def _predict(
        self, observation: torch.Tensor | dict[str, torch.Tensor], deterministic: bool = False
    ) -> torch.Tensor:
        assert isinstance(observation, torch.Tensor)  # a Box space (checked when built)
        obs = self.obs_normalizer(observation)
        return self.action_normalizer.unnormalize(self._sample_actions(obs, deterministic))

    def _export_layout(self) -> GraphLayout:
        """A ``noise`` input: the DDIM start, ``fixed_noise`` for ``deterministic=True``."""
        return GraphLayout(noise=tuple(float(v) for v in self.fixed_noise.cpu()))

    def _export_step(
        self,
        observation: torch.Tensor,
        state: tuple[torch.Tensor, ...],
        episode_start: torch.Tensor | None,
        noise: torch.Tensor | None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
        """Every DDIM step unrolled, from ``noise`` (B, sample_dim)."""
        assert noise is not None  # the layout of a DiffusionPolicy's graph has a noise input
        return self.sample(self.obs_normalizer(observation), noise)[:, : self.act_dim], state
