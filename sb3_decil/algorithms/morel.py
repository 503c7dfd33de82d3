"""MOReL: Model-Based Offline Reinforcement Learning (Kidambi et al., NeurIPS 2020).

From the demos alone (no env access):

1. an ensemble of ``n_models`` dynamics models f_i(x, a) -> x' (one batched module,
   :class:`EnsembleMLP`; each predicts the normalized state change), plus a reward model
   when the reward is not known;
2. the unknown state-action detector (USAD): ``disc(x, a) = max_{i,j} ||f_i(x, a) - f_j(x, a)||``
   (normalized units) and ``U(x, a) = disc(x, a) > threshold``, with the threshold set from
   the largest disagreement on the training data (times ``threshold_scale``);
3. the pessimistic MDP (:class:`PessimisticMDP`, a Gymnasium env): start states from the
   demos, transitions from a random ensemble member, and a HALT state (reward ``-halt_penalty``,
   episode over) wherever U is true;
4. a policy trained in it with Stable-Baselines3's PPO, initialized by behaviour cloning on the
   demos (the paper initializes its policy with BC).

Two objects: :class:`MOReLRun`, the algorithm (steps 1-4, and what PPO reports), and
:class:`MOReL`, the policy users construct, train, ``predict`` with and save (the ensemble,
reward model, threshold and PPO's actor-critic, what a checkpoint holds, with the model
queries), which holds its run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from sb3_decil.data.batch import TransitionBatch
from sb3_decil.data.demos import Demos, as_demos
from sb3_decil.errors import DemosError, HyperparameterError
from sb3_decil.nn import SkipSumMLP
from sb3_decil.policies.base import ImitationPolicy
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter
from sb3_decil.rewards import LEARNED, REWARD_FUNCTIONS, RewardFunction
from sb3_decil.trainer import fit, resolve_seed
from sb3_decil.training import (
    MAX_BUDGET,
    EpochCallback,
    TrainingHooks,
    TrainingInterrupted,
    check_budget,
    default_epochs,
    positive_int,
    stop_on_interrupt,
    train,
)


def checked_rewards(
    reward_fn: RewardFunction,
    observations: np.ndarray,
    actions: np.ndarray,
    next_observations: np.ndarray,
) -> np.ndarray:
    """``reward_fn``'s (B,) float64 rewards for B rows; ``ValueError`` unless it returns B
    finite numbers (errors raised inside ``reward_fn`` itself pass through)."""
    returned = reward_fn(observations, actions, next_observations)
    rows = len(observations)
    if returned is None:
        raise ValueError(f"reward_fn returned None: it must return one reward per row ({rows},)")
    try:
        rewards = np.asarray(returned, np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"reward_fn must return one number per row: {error}") from error
    rewards = rewards.reshape(-1) if rewards.size == rows else rewards
    if rewards.shape != (rows,):
        raise ValueError(
            f"reward_fn must return one reward per row, shape ({rows},), got {rewards.shape}"
        )
    if not np.all(np.isfinite(rewards)):
        raise ValueError("reward_fn returned a NaN or inf reward")
    return rewards


@dataclass(frozen=True)
class MOReLHyperparameters(Hyperparameters):
    """The shared settings with smaller defaults (``hidden_dim=128`` and ``n_layers=2`` size
    the dynamics and reward models; ``learning_rate=1e-3`` and ``weight_decay=1e-3`` train
    them and the BC initialization), plus:

    Attributes:
        fit_steps: gradient steps of the model fit and of the BC initialization when
            ``learn_from_demos`` gets no ``n_epochs``. Few steps and weight decay keep the
            models smooth, so that their disagreement grows off the demos' states.
        n_models: dynamics models in the ensemble (the paper: 4).
        threshold_scale: USAD threshold = this times the largest disagreement on the
            training transitions (1: anything more uncertain than every demo step is unknown;
            < 1 is more pessimistic).
        halt_penalty: kappa, the reward (negated) of entering HALT, in reward units.
        reward: ``"learned"`` (a model fit to the demos' rewards) or the name of a known
            reward in :data:`sb3_decil.rewards.REWARD_FUNCTIONS` (``"intersection"``: the
            Intersection env's, declared by its registration).
        start_states: ``"initial"`` (the demos' first states: the paper's rho_0) or
            ``"all"`` (every demo state).
        horizon: steps per episode of the pessimistic MDP (None: the demos' longest episode).
        rl_steps: PPO environment steps in the pessimistic MDP (0: the BC initialization
            only).
        rl_learning_rate: PPO's Adam learning rate.
        rl_n_envs: parallel pessimistic-MDP copies PPO collects from.
        rl_n_steps: steps per env per PPO update.
        rl_target_kl: PPO's early stop of an update at this KL (None: off).
        policy_net_arch: hidden layers of PPO's actor and critic MLPs (at most 64 layers).
        log_std_init: initial log std of PPO's Gaussian (raw action units).
        bc_init: initialize PPO's actor mean by behaviour cloning on the demos.
        gamma: discount of the pessimistic MDP.
    """

    hidden_dim: int = hyperparameter(128, low=1, high=65_536)
    n_layers: int = hyperparameter(2, low=1, high=64)
    learning_rate: float = hyperparameter(1e-3, low=0.0, low_inclusive=False)
    weight_decay: float = hyperparameter(1e-3, low=0.0)
    fit_steps: int = hyperparameter(300, low=1, high=MAX_BUDGET)
    n_models: int = hyperparameter(4, low=2, high=64)
    threshold_scale: float = hyperparameter(1.0, low=0.0, low_inclusive=False)
    halt_penalty: float = hyperparameter(20.0, low=0.0)
    reward: str = hyperparameter("learned")
    start_states: str = hyperparameter("initial", choices=("initial", "all"))
    horizon: int | None = hyperparameter(None, low=1)
    rl_steps: int = hyperparameter(20_480, low=0)
    rl_learning_rate: float = hyperparameter(1e-4, low=0.0, low_inclusive=False)
    rl_n_envs: int = hyperparameter(8, low=1, high=1024)
    rl_n_steps: int = hyperparameter(256, low=2)
    rl_target_kl: float | None = hyperparameter(0.02, low=0.0, low_inclusive=False)
    policy_net_arch: tuple[int, ...] = hyperparameter((64, 64), low=1, high=65_536, max_length=64)
    log_std_init: float = hyperparameter(-1.0, low=-20.0, high=2.0)
    bc_init: bool = hyperparameter(True)
    gamma: float = hyperparameter(0.99, low=0.0, high=1.0)

    def check(self) -> None:
        super().check()
        if self.reward != LEARNED and self.reward not in REWARD_FUNCTIONS:
            raise HyperparameterError(
                f"reward must be 'learned' or one of {sorted(REWARD_FUNCTIONS)}, "
                f"got {self.reward!r}"
            )


class EnsembleMLP(nn.Module):
    """``n_members`` independent ReLU MLPs evaluated together: one batched matmul per layer
    (weights stacked as (n_members, in, out)), no Python loop over members.

    Shapes: input (B, in_dim), shared by every member, or (n_members, B, in_dim) -> output
    (n_members, B, out_dim). Each member is initialized as ``nn.Linear`` would be.
    """

    def __init__(
        self, n_members: int, in_dim: int, out_dim: int, hidden_dim: int, n_layers: int
    ) -> None:
        super().__init__()
        self.n_members = n_members
        widths = [in_dim] + [hidden_dim] * n_layers + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(torch.empty(n_members, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(
                nn.Parameter(torch.empty(n_members, 1, fan_out).uniform_(-bound, bound))
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.expand(self.n_members, *x.shape)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                x = torch.relu(x)
        return x


def max_pairwise_distance(predictions: torch.Tensor) -> torch.Tensor:
    """USAD's disagreement: (n_members, B, dim) predictions -> (B,) the largest L2 distance
    between any two members' predictions of the same row."""
    rows = predictions.transpose(0, 1)  # (B, n_members, dim)
    return torch.cdist(rows, rows).amax(dim=(1, 2))


@dataclass(frozen=True)
class RewardBatch(TransitionBatch):
    """Normalized transitions plus ``rew`` (B,), the standardized demo rewards."""

    rew: torch.Tensor | None = None


@contextlib.contextmanager
def isolated_global_rngs() -> Iterator[None]:
    """Restore Python's, NumPy's and torch's global generators on exit (SB3 reseeds them)."""
    # SB3's set_random_seed reseeds NumPy's legacy global generator: save and restore it.
    python_state, numpy_state = random.getstate(), np.random.get_state()  # noqa: NPY002
    with torch.random.fork_rng(devices=[]):
        try:
            yield
        finally:
            random.setstate(python_state)
            np.random.set_state(numpy_state)  # noqa: NPY002


class PessimisticMDP(gym.Env):
    """MOReL's pessimistic MDP over a trained :class:`MOReL`'s models, in raw units.

    * Observation: the env's (obs_dim,) state; reset draws one of ``start_states`` (N, obs_dim)
      uniformly.
    * Action: clipped to the policy's action bounds.
    * Step from (x, a): if ``disc(x, a) > threshold`` the episode enters HALT: reward
      ``-halt_penalty``, ``terminated=True``, ``info["halt"] = True`` and the observation stays
      x (HALT is absorbing, so nothing follows). Otherwise x' is the prediction of an ensemble
      member drawn uniformly, and the reward is ``reward_fn(x, a, x')`` (default: the learned
      reward model).
    * Episodes are truncated after ``horizon`` steps. ``info["disagreement"]`` is disc(x, a).
    """

    metadata = {"render_modes": []}
    action_space: spaces.Box  # MOReL's (no Discrete actions)

    def __init__(
        self,
        model: MOReL,
        start_states: np.ndarray,
        horizon: int,
        reward_fn: RewardFunction | None = None,
    ) -> None:
        super().__init__()
        if not model.is_fitted or not math.isfinite(model.usad_threshold):
            raise RuntimeError("this MOReL is not trained yet: call learn_from_demos first")
        start_states = np.asarray(start_states, dtype=np.float32)
        if (
            start_states.ndim != 2
            or start_states.shape[1] != model.obs_dim
            or not len(start_states)
            or not np.all(np.isfinite(start_states))
        ):
            raise ValueError(
                f"start_states must be finite, of shape (N, {model.obs_dim}), got shape "
                f"{start_states.shape}"
            )
        horizon = positive_int("horizon", horizon)
        if reward_fn is not None and not callable(reward_fn):
            raise TypeError(f"reward_fn must be callable, got {type(reward_fn).__name__}")
        if reward_fn is None and model.reward_model is None:
            raise ValueError(
                f"this MOReL has no learned reward (reward={model.reward!r}): pass reward_fn"
            )
        self.model = model
        self.start_states = start_states
        self.horizon = horizon
        self.reward_fn = reward_fn
        self.observation_space = model.observation_space
        self.action_space = model.action_space
        self._state: np.ndarray | None = None
        self._t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._state = self.start_states[self.np_random.integers(len(self.start_states))].copy()
        self._t = 0
        return self._state.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float32)
        if action.size != self.model.act_dim:
            raise ValueError(f"action must be {self.model.act_dim} numbers, got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action must be finite, got NaN or inf")
        action = np.clip(action.reshape(1, -1), self.action_space.low, self.action_space.high)
        obs = self._state[None]
        members, disagreement = self.model.model_step(obs, action)
        self._t += 1
        truncated = self._t >= self.horizon
        info = {"disagreement": float(disagreement[0]), "halt": False}
        if disagreement[0] > self.model.usad_threshold:
            info["halt"] = True
            return self._state.copy(), -float(self.model.halt_penalty), True, False, info
        next_obs = members[self.np_random.integers(len(members)), 0]
        if self.reward_fn is None:
            reward = float(self.model.predict_reward(obs, action)[0])
        else:
            reward = checked_rewards(self.reward_fn, obs, action, next_obs[None])[0]
        self._state = next_obs.astype(np.float32)
        return self._state.copy(), reward, False, truncated, info


class _NormalizedObservation(gym.ObservationWrapper):
    """Observations as the actor sees them, ``(obs - mean) / scale`` in float32 (written out
    because ``TransformObservation`` changed its signature between gymnasium 0.29 and 1.x)."""

    def __init__(
        self, env: gym.Env, mean: np.ndarray, scale: np.ndarray, space: gym.spaces.Space
    ) -> None:
        super().__init__(env)
        self.observation_space = space
        self._mean, self._scale = mean, scale

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return ((observation - self._mean) / self._scale).astype(np.float32)


class _ActorCritic(ActorCriticPolicy):
    """SB3's ``ActorCriticPolicy``, built on ``device``: SB3 builds its MLPs on ``self.device``,
    which is the CPU while the policy has no parameters yet; here it is ``device`` then (the
    meta device while a checkpoint's layout is checked, at no memory cost)."""

    def __init__(self, *args: Any, device: torch.device, **kwargs: Any) -> None:
        self._build_device = torch.device(device)
        super().__init__(*args, **kwargs)

    @property
    def device(self) -> torch.device:
        for parameter in self.parameters():
            return parameter.device
        return self._build_device


class MOReL(ImitationPolicy):
    """MOReL from demos; itself an sb3_decil policy whose ``predict`` is PPO's mean action.

    ``MOReL(observation_space, action_space, seed=0).learn_from_demos(demos)`` fits the
    ensemble (and reward model), the USAD threshold, the BC initialization and PPO in the
    pessimistic MDP (its :class:`MOReLRun`, ``run``, does it). Hyperparameters in
    :class:`MOReLHyperparameters`. The checkpoint holds the ensemble, reward model, threshold
    and the SB3 ``ActorCriticPolicy``'s weights (``actor.*``) in safetensors; no pickle.
    """

    Hyperparameters = MOReLHyperparameters
    action_space: spaces.Box  # (no Discrete actions)
    # the settings' types, for the attributes that read them
    fit_steps: int
    n_models: int
    threshold_scale: float
    halt_penalty: float
    reward: str
    start_states: str
    horizon: int | None
    rl_steps: int
    rl_learning_rate: float
    rl_n_envs: int
    rl_n_steps: int
    rl_target_kl: float | None
    policy_net_arch: tuple[int, ...]
    log_std_init: float
    bc_init: bool
    gamma: float
    # buffers (_build)
    reward_mean: torch.Tensor
    reward_scale: torch.Tensor
    threshold: torch.Tensor

    def _build(self) -> None:
        in_dim = self.obs_dim + self.act_dim
        self.dynamics = EnsembleMLP(
            self.n_models, in_dim, self.obs_dim, self.hidden_dim, self.n_layers
        )
        self.reward_model = (
            SkipSumMLP(in_dim, 1, self.hidden_dim, self.n_layers)
            if self.reward == LEARNED
            else None
        )
        self.register_buffer("reward_mean", torch.zeros(()))
        self.register_buffer("reward_scale", torch.ones(()))
        self.register_buffer("threshold", torch.full((), math.inf))
        self.actor = _ActorCritic(
            spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32),
            self.action_space,
            lambda _: self.rl_learning_rate,
            net_arch=list(self.policy_net_arch),
            log_std_init=self.log_std_init,
            device=self.threshold.device,  # torch's default device, where the buffers are
        )
        self.run = MOReLRun(self)

    @property
    def training_info(self) -> dict[str, float]:
        """The run's :attr:`MOReLRun.training_info`."""
        return self.run.training_info

    def entries_allowed_infinite(self) -> frozenset[str]:
        """The USAD threshold is inf until training sets it."""
        return frozenset({"threshold"})

    @property
    def usad_threshold(self) -> float:
        """The USAD threshold on disc(x, a), normalized units (inf before training)."""
        return float(self.threshold)

    # ------------------------------------------------------------------ models
    def _model_inputs(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return torch.cat([obs, act], dim=-1)

    def compute_loss(
        self, batch: TransitionBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The model fit's loss: the mean over members of the MSE of the predicted normalized
        state change (over the rows whose x_{t+1} followed a_t), plus the reward model's MSE
        on standardized rewards when the batch carries rewards."""
        inputs = self._model_inputs(batch.obs, batch.act)
        squared = (self.dynamics(inputs) - (batch.next_obs - batch.obs)).square().mean(dim=(0, 2))
        if batch.action_executed is None:
            dynamics_loss = squared.mean()
        else:  # x_{t+1} followed another action than a_t (DAgger, DART): no dynamics target
            weight = batch.action_executed.to(squared.dtype)
            dynamics_loss = (squared * weight).sum() / weight.sum().clamp(min=1.0)
        parts = {"dynamics_loss": dynamics_loss}
        loss = dynamics_loss
        if (
            self.reward_model is not None
            and isinstance(batch, RewardBatch)
            and batch.rew is not None
        ):
            reward_loss = F.mse_loss(self.reward_model(inputs)[:, 0], batch.rew)
            parts["reward_loss"] = reward_loss
            loss = loss + reward_loss
        parts["loss"] = loss
        return loss, parts

    def configure_optimizers(self) -> list[torch.optim.Optimizer]:
        """One Adam over the ensemble and reward model (PPO's actor has its own)."""
        modules = [self.dynamics] + ([self.reward_model] if self.reward_model is not None else [])
        parameters = [p for module in modules for p in module.parameters()]
        return [
            torch.optim.Adam(
                parameters,
                lr=self.learning_rate,
                weight_decay=self.weight_decay,
                **self.optimizer_kwargs,
            )
        ]

    def to_batch(self, demos: Demos) -> TransitionBatch:
        """Normalized transitions, with standardized rewards when the reward is learned."""
        batch = cast(TransitionBatch, super().to_batch(demos))  # ImitationPolicy's
        if self.reward_model is None or demos.rewards is None:
            return batch
        rewards = torch.as_tensor(demos.rewards, dtype=torch.float32, device=self.device)
        return RewardBatch(
            **{field.name: getattr(batch, field.name) for field in dataclasses.fields(batch)},
            rew=(rewards - self.reward_mean) / self.reward_scale,
        )

    def _as_tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(array, dtype=np.float32), device=self.device)

    def model_step(
        self, observations: np.ndarray, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every member's next state (n_models, B, obs_dim), raw units, and USAD's
        disagreement disc (B,), normalized units, for observations (B, obs_dim) and
        actions (B, act_dim)."""
        with torch.no_grad():
            obs = self.obs_normalizer(self._as_tensor(observations))
            act = self.action_normalizer(self._as_tensor(actions))
            predicted = obs + self.dynamics(self._model_inputs(obs, act))
            disagreement = max_pairwise_distance(predicted)
            members = self.obs_normalizer.unnormalize(predicted)
        return members.cpu().numpy(), disagreement.cpu().numpy()

    def disagreement(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """USAD's disc(x, a) (B,): the largest distance between two members' predicted next
        states, in normalized state units."""
        return self.model_step(observations, actions)[1]

    def is_unknown(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """USAD's U(x, a) (B,) bool: where the pessimistic MDP halts."""
        return self.disagreement(observations, actions) > self.usad_threshold

    def predict_reward(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The learned reward (B,) in raw reward units."""
        if self.reward_model is None:
            raise RuntimeError(f"this MOReL uses the known reward {self.reward!r}, not a model")
        with torch.no_grad():
            obs = self.obs_normalizer(self._as_tensor(observations))
            act = self.action_normalizer(self._as_tensor(actions))
            reward = self.reward_model(self._model_inputs(obs, act))[:, 0]
            reward = reward * self.reward_scale + self.reward_mean
        return reward.cpu().numpy()

    def pessimistic_mdp(
        self,
        start_states: np.ndarray,
        reward_fn: RewardFunction | None = None,
        horizon: int | None = None,
    ) -> PessimisticMDP:
        """The pessimistic MDP of the trained models: :meth:`MOReLRun.pessimistic_mdp`."""
        return self.run.pessimistic_mdp(start_states, reward_fn, horizon)

    # ------------------------------------------------------------------ policy
    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action_normalizer(self.actor._predict(obs, deterministic=True))

    def _predict(
        self, observation: torch.Tensor | dict[str, torch.Tensor], deterministic: bool = False
    ) -> torch.Tensor:
        """PPO's mean action (raw units) for raw observations."""
        assert isinstance(observation, torch.Tensor)  # a Box space (checked when built)
        return self.actor._predict(self.obs_normalizer(observation), deterministic=True)

    # ------------------------------------------------------------------ training
    def learn_from_demos(
        self,
        demos: Demos | Any,
        n_epochs: int | None = None,
        batch_size: int = 1024,
        val_demos: Demos | Any | None = None,
        seed: int | None = None,
        progress_bar: bool = False,
        callback: EpochCallback | BaseCallback | list[BaseCallback] | TrainingHooks | None = None,
        gradient_steps: int | None = None,
        reward_fn: RewardFunction | None = None,
    ) -> list[dict[str, float]]:
        """Fit the models, the USAD threshold, the BC initialization and PPO (see the module
        docstring; :meth:`MOReLRun.learn`).

        Arguments as in :meth:`~sb3_decil.policies.base.ImitationPolicy.learn_from_demos`;
        ``n_epochs`` (or ``gradient_steps``), ``batch_size``, ``val_demos`` and ``callback``
        apply to the model fit (the budget and ``batch_size`` to the BC initialization too).
        ``reward_fn`` overrides the reward in the pessimistic MDP (a
        :data:`~sb3_decil.rewards.RewardFunction`). Returns the model fit's log. A second call
        continues from the current weights (normalizers kept) and resets the threshold from the new
        demos.
        """
        return self.run.learn(
            demos,
            n_epochs=n_epochs,
            batch_size=batch_size,
            val_demos=val_demos,
            seed=seed,
            progress_bar=progress_bar,
            callback=callback,
            reward_fn=reward_fn,
            gradient_steps=gradient_steps,
        )


class MOReLRun:
    """The MOReL algorithm of one :class:`MOReL` policy (``policy.run``): it trains the
    policy's networks from demos, step by step (:meth:`learn`): the model fit
    (:meth:`fit_models`), the USAD threshold (:meth:`set_threshold`), the BC initialization of
    the actor (:meth:`behaviour_clone`) and PPO in the pessimistic MDP (:meth:`train_rl`)."""

    def __init__(self, policy: MOReL) -> None:
        self.policy = policy
        self.training_info: dict[str, float] = {}
        """After :meth:`learn`: ``threshold``, the pessimistic MDP's mean episode return and
        halt rate over PPO's last episodes (``model_return``, ``halt_rate``), ``rl_steps``."""

    def learn(
        self,
        demos: Demos | Any,
        n_epochs: int | None = None,
        batch_size: int = 1024,
        val_demos: Demos | Any | None = None,
        seed: int | None = None,
        progress_bar: bool = False,
        callback: EpochCallback | BaseCallback | list[BaseCallback] | TrainingHooks | None = None,
        reward_fn: RewardFunction | None = None,
        gradient_steps: int | None = None,
    ) -> list[dict[str, float]]:
        """What :meth:`MOReL.learn_from_demos` does (same arguments and log); every argument
        is checked before any fitting."""
        policy = self.policy
        demos = as_demos(demos)
        check_budget(n_epochs, gradient_steps, batch_size)
        self.check(demos, reward_fn)
        seed = resolve_seed(policy, seed)
        if n_epochs is None and gradient_steps is None:
            n_epochs = default_epochs(len(demos), batch_size, policy.fit_steps)
        log: list[dict[str, float]] = []
        with stop_on_interrupt(
            lambda: (
                "MOReL interrupted; the policy keeps what was trained so far and skips the "
                "later steps (model fit, threshold, BC initialization, PPO)"
            )
        ):
            try:
                log = self.fit_models(
                    demos,
                    n_epochs=n_epochs,
                    batch_size=batch_size,
                    val_demos=val_demos,
                    seed=seed,
                    progress_bar=progress_bar,
                    callback=callback,
                    gradient_steps=gradient_steps,
                )
            except TrainingInterrupted as interrupted:  # the fit's epochs are still returned
                log = interrupted.log
                raise
            self.set_threshold(demos)
            if policy.bc_init:
                self.behaviour_clone(demos, n_epochs, gradient_steps, batch_size, seed)
            if policy.rl_steps > 0:
                self.train_rl(demos, seed, reward_fn)
        self.training_info["threshold"] = policy.usad_threshold
        return log

    def check(self, demos: Demos, reward_fn: RewardFunction | None) -> None:
        """Named errors for demos MOReL cannot learn from and for a bad ``reward_fn`` (called
        on one demo row, as the pessimistic MDP calls it)."""
        policy = self.policy
        demos.check_spaces(policy.observation_space, policy.action_space)
        if policy.reward == LEARNED and demos.rewards is None and reward_fn is None:
            raise DemosError(
                "MOReL with reward='learned' needs demos with rewards; these have none (pass "
                "reward_fn, or a known reward such as reward='intersection')"
            )
        if demos.action_executed is not None and not demos.action_executed.any():
            raise DemosError(
                "MOReL's dynamics models need steps whose next state followed the labelled "
                "action; every step of these demos has action_executed False"
            )
        if reward_fn is not None:
            if not callable(reward_fn):
                raise TypeError(f"reward_fn must be callable, got {type(reward_fn).__name__}")
            rows = slice(0, 1)  # one row, as the pessimistic MDP calls it
            checked_rewards(
                reward_fn,
                demos.observations[rows],
                demos.actions[rows],
                demos.next_observations[rows],
            )

    def fit_models(self, demos: Demos, **fit_kwargs: Any) -> list[dict[str, float]]:
        """Fit the ensemble and reward model (the policy's ``compute_loss``) with the trainer;
        the reward standardization is set on the first fit. ``fit_kwargs``: those of
        :func:`sb3_decil.trainer.fit`. Returns its log."""
        policy = self.policy
        if not policy.is_fitted and policy.reward_model is not None and demos.rewards is not None:
            policy.reward_mean.fill_(float(demos.rewards.mean()))
            policy.reward_scale.fill_(max(float(demos.rewards.std()), 1e-6))
        return fit(policy, demos, **fit_kwargs)

    def set_threshold(self, demos: Demos) -> None:
        """USAD's threshold: ``threshold_scale`` times the largest disagreement on the demo
        steps whose next state followed their action."""
        policy = self.policy
        rows = slice(None) if demos.action_executed is None else demos.action_executed
        disagreement = policy.disagreement(demos.observations[rows], demos.actions[rows])
        policy.threshold.fill_(float(disagreement.max()) * policy.threshold_scale)

    def behaviour_clone(
        self,
        demos: Demos,
        n_epochs: int | None,
        gradient_steps: int | None,
        batch_size: int,
        seed: int,
    ) -> None:
        """Fit PPO's actor mean to the demo actions (MSE in normalized action units)."""
        policy = self.policy
        actor = policy.actor
        data = policy.to_batch(demos)

        def loss_fn(
            batch: TransitionBatch, generator: torch.Generator
        ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
            mean = actor.get_distribution(batch.obs).mode()
            loss = F.mse_loss(policy.action_normalizer(mean), batch.act)
            return loss, {"loss": loss}

        optimizer = torch.optim.Adam(actor.parameters(), lr=policy.learning_rate)
        train(
            actor,
            loss_fn,
            [optimizer],
            data,
            n_epochs=n_epochs,
            gradient_steps=gradient_steps,
            batch_size=batch_size,
            seed=seed + 1,
            description="MOReL BC init",
        )

    def pessimistic_mdp(
        self,
        start_states: np.ndarray,
        reward_fn: RewardFunction | None = None,
        horizon: int | None = None,
    ) -> PessimisticMDP:
        """The pessimistic MDP of the trained models (see :class:`PessimisticMDP`), starting
        from ``start_states`` (N, obs_dim) in raw units; ``reward_fn`` defaults to the known
        reward named by ``reward``, else the learned one; ``horizon`` to the ``horizon``
        setting (then 20). ``RuntimeError`` before training."""
        policy = self.policy
        if reward_fn is None and policy.reward != LEARNED:
            reward_fn = REWARD_FUNCTIONS[policy.reward]
        if horizon is None:
            horizon = policy.horizon or 20
        return PessimisticMDP(policy, start_states, horizon, reward_fn)

    def rl_env(self, demos: Demos, reward_fn: RewardFunction | None) -> Callable[[], gym.Env]:
        """A factory of Monitor-wrapped pessimistic MDPs with normalized observations, starting
        where ``start_states`` says, ``horizon`` steps long (default: the longest demo)."""
        policy = self.policy
        if policy.start_states == "initial":
            first = np.append(True, demos.episode_index[1:] != demos.episode_index[:-1])
            starts = demos.observations[first]
        else:
            starts = demos.states()
        _, lengths = np.unique(demos.episode_index, return_counts=True)
        horizon = policy.horizon or int(lengths.max())
        mean = policy.obs_normalizer.mean.cpu().numpy()
        scale = policy.obs_normalizer.scale.cpu().numpy()

        def make() -> gym.Env:
            env: gym.Env = self.pessimistic_mdp(starts, reward_fn, horizon)
            env = _NormalizedObservation(env, mean, scale, policy.actor.observation_space)
            return Monitor(env, info_keywords=("halt",))

        return make

    def train_rl(self, demos: Demos, seed: int, reward_fn: RewardFunction | None) -> None:
        """PPO (Stable-Baselines3's) in the pessimistic MDP, starting from the policy's actor.
        Ctrl-C stops it and keeps the weights of the last finished update."""
        policy = self.policy
        make = self.rl_env(demos, reward_fn)
        venv = DummyVecEnv([make for _ in range(policy.rl_n_envs)])
        with isolated_global_rngs():
            agent = PPO(
                "MlpPolicy",
                venv,
                learning_rate=policy.rl_learning_rate,
                n_steps=policy.rl_n_steps,
                batch_size=min(256, policy.rl_n_steps * policy.rl_n_envs),
                gamma=policy.gamma,
                target_kl=policy.rl_target_kl,
                policy_kwargs={
                    "net_arch": list(policy.policy_net_arch),
                    "log_std_init": policy.log_std_init,
                },
                seed=seed % 2**32,  # NumPy's seed range (unchanged below it)
                device=policy.device,
                verbose=0,
            )
            agent.policy.load_state_dict(policy.actor.state_dict())
            # SB3's default logger makes an empty /tmp/SB3-<time> folder on every learn()
            agent.set_logger(Logger(folder=None, output_formats=[]))
            with stop_on_interrupt(
                lambda: (
                    f"PPO interrupted after {agent.num_timesteps} of {policy.rl_steps} "
                    "steps; the policy keeps the weights trained so far"
                ),
                stacklevel=6,
            ):
                try:
                    agent.learn(total_timesteps=policy.rl_steps)
                finally:  # the last finished update's weights, also after a Ctrl-C
                    policy.actor.load_state_dict(agent.policy.state_dict())
        policy.actor.set_training_mode(False)
        assert agent.ep_info_buffer is not None  # made by learn
        episodes = list(agent.ep_info_buffer)
        venv.close()
        self.training_info.update(
            {
                "rl_steps": float(agent.num_timesteps),
                "model_return": float(np.mean([e["r"] for e in episodes]))
                if episodes
                else math.nan,
                "halt_rate": float(np.mean([e["halt"] for e in episodes]))
                if episodes
                else math.nan,
            }
        )
