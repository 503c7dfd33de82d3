"""DART: Disturbances for Augmenting Robot Trajectories (Laskey et al., CoRL 2017).

An interactive imitation method: the expert is rolled out with Gaussian noise N(0, Sigma_k)
added to the actions it *executes*, while its clean action is recorded as the label, so the
demonstrations show how the expert recovers from the errors a learner would make. After each
iteration all data are aggregated, a supervised learner (BC by default, any sb3_decil
supervised policy) is retrained from scratch, and Sigma_{k+1} is re-estimated as the learner's
error covariance on the supervisor's states of iteration k (the paper's update):

    Sigma_hat = mean over episodes of (1/T) sum_t (u*_t - pi(x_t)) (u*_t - pi(x_t))^T,

optionally rescaled to trace alpha / T (the paper's alpha: the expected total squared action
error over an episode). Sigma_0 = 0, so iteration 0 is plain behaviour cloning.

Which pi: by default (``noise_estimate="heldout"``) the learner that was deployed while
iteration k was collected, i.e. trained on every earlier round but not on these states. The
literal estimate (``"train"``: the learner retrained on all data, iteration k included) is its
*training* error, which a network that memorizes a few demos drives towards 0 (and DART
towards BC).

Two objects: :class:`DARTRun`, the algorithm (the aggregated data, the history and the steps
of a round, building and training the supervised learners), and :class:`DART`, the policy users
construct, train, ``predict`` with and save (the deployed learner and Sigma, what a checkpoint
holds), which holds its run. :func:`learn_many_from_demos` and :func:`learn_many_from_expert`
step K runs in lockstep, each round's K learners trained together.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from sb3_decil.data.batch import TransitionBatch
from sb3_decil.data.collect import derived_seed
from sb3_decil.data.demos import Demos, as_demos
from sb3_decil.data.rollout import ExpertLike, rollout_episode
from sb3_decil.errors import HyperparameterError, short_repr
from sb3_decil.evaluation import EnvFactory, seeded_env_factory
from sb3_decil.policies.base import ImitationPolicy, policy_class
from sb3_decil.policies.hyperparameters import Hyperparameters, hyperparameter
from sb3_decil.spaces import check_spaces_match
from sb3_decil.trainer import learn_many, resolve_seed
from sb3_decil.training import (
    EpochCallback,
    TrainingHooks,
    check_budget,
    positive_int,
    stop_on_interrupt,
)

ALGORITHMS_PACKAGE = "sb3_decil.algorithms"
SHARED_NAMES = Hyperparameters.names()
"""The settings DART passes on to its learner unchanged."""


@dataclass(frozen=True)
class DARTHyperparameters(Hyperparameters):
    """The shared settings (passed on to the learner), plus:

    Attributes:
        learner: the supervised policy retrained every iteration: a registered policy class
            name (``"BC"``, ``"DeCIL"``, ``"NoisyBC"``...; not DART or MOReL).
        learner_options: the learner's own hyperparameters as a JSON object, e.g.
            ``'{"variant": "joint"}'`` for DeCIL (a dict is accepted and stored as JSON).
        alpha: None uses the paper's estimate Sigma_hat as is; a value rescales it to trace
            ``alpha / T`` (T the mean episode length), i.e. an expected total squared action
            error of ``alpha`` per episode, in raw action units squared.
        noise_estimate: ``"heldout"``: Sigma_{k+1} from the learner trained before round k's
            episodes were added (its error on unseen supervisor states); ``"train"``: from the
            learner retrained on them (the paper's formula read literally; its training
            error). The very first data, with no trained learner yet, always use ``"train"``.
    """

    learner: str = hyperparameter("BC")
    learner_options: str = hyperparameter("{}")
    alpha: float | None = hyperparameter(None, low=0.0, low_inclusive=False)
    noise_estimate: str = hyperparameter("heldout", choices=("heldout", "train"))

    def __post_init__(self) -> None:
        if isinstance(self.learner_options, Mapping):  # stored as JSON, like a checkpoint's
            try:
                options = json.dumps(dict(self.learner_options), sort_keys=True)
            except (TypeError, ValueError, RecursionError) as error:  # a huge int included
                raise HyperparameterError(
                    f"learner_options must be JSON-able (numbers, strings, lists): {error}"
                ) from None
            object.__setattr__(self, "learner_options", options)
        super().__post_init__()

    def learner_kwargs(self) -> dict[str, Any]:
        """The learner's constructor keyword arguments (shared settings + options)."""
        shared = {name: getattr(self, name) for name in SHARED_NAMES}
        return {**shared, **json.loads(self.learner_options)}

    def check(self) -> None:
        try:
            cls = policy_class(self.learner)
        except KeyError:
            raise HyperparameterError(
                f"learner must name a registered sb3_decil policy class, got {self.learner!r}"
            ) from None
        if cls.__module__.startswith(ALGORITHMS_PACKAGE):
            raise HyperparameterError(f"learner must be a supervised policy, got {self.learner!r}")
        try:
            options = json.loads(self.learner_options)
        except (ValueError, RecursionError) as error:  # also: an int beyond the digit limit
            text = short_repr(str(error) or "nested too deeply", 200)
            raise HyperparameterError(f"learner_options is not JSON: {text}") from None
        if not isinstance(options, dict):
            raise HyperparameterError(
                f"learner_options must be a JSON object, got {self.learner_options!r}"
            )
        overlap = sorted(set(options) & set(SHARED_NAMES))
        if overlap:
            raise HyperparameterError(
                f"learner_options must not repeat DART's own settings {overlap}; set them on DART"
            )
        cls.Hyperparameters.from_dict(self.learner_kwargs())  # the learner's own validation


def sample_noise(covariance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One draw of N(0, covariance) (act_dim,), for any symmetric positive semi-definite
    covariance, singular ones included (through its eigendecomposition)."""
    values, vectors = np.linalg.eigh(np.asarray(covariance, dtype=np.float64))
    root = vectors * np.sqrt(np.clip(values, 0.0, None))
    return root @ rng.standard_normal(len(values))


def noisy_expert_episode(
    env: Any,
    expert: ExpertLike,
    covariance: np.ndarray,
    rng: np.random.Generator,
    seed: int | None = None,
) -> dict[str, np.ndarray]:
    """One episode of ``expert`` executing its action plus N(0, covariance) noise.

    The executed action is clipped to the env's action bounds. Returns
    :func:`~sb3_decil.data.rollout.rollout_episode`'s arrays: ``actions`` (T, act_dim) are the
    expert's clean actions (the labels), ``executed_actions`` (T, act_dim) what the env
    received.
    """
    covariance = np.asarray(covariance, dtype=np.float64)
    space = env.action_space
    low, high = (space.low, space.high) if isinstance(space, spaces.Box) else (-np.inf, np.inf)

    def execute(label: np.ndarray) -> np.ndarray:
        if label.shape != covariance.shape[:1]:
            raise ValueError(
                f"the expert must return actions of shape {covariance.shape[:1]}, got {label.shape}"
            )
        if not np.all(np.isfinite(label)):
            raise ValueError("the expert returned an action with NaN or inf")
        return np.clip(label + sample_noise(covariance, rng), low, high)

    return rollout_episode(env, expert, seed, execute=execute)


def _labelled_demos(episodes: list[dict[str, np.ndarray]]) -> Demos:
    """Demos of :func:`noisy_expert_episode` results: the clean labels as actions, and
    ``action_executed`` False on the steps whose executed action differed from the label
    (x_{t+1} followed the noisy action, so next-state targets skip them)."""
    demos = Demos.from_episodes(
        {"observations": e["observations"], "actions": e["actions"], "rewards": e["rewards"]}
        for e in episodes
    )
    executed = np.concatenate(
        [np.all(e["executed_actions"] == e["actions"], axis=1) for e in episodes]
    )
    return Demos(
        demos.observations,
        demos.actions,
        demos.next_observations,
        demos.episode_index,
        demos.rewards,
        action_executed=None if executed.all() else executed,
    )


def concatenate_demos(first: Demos, second: Demos) -> Demos:
    """``first`` then ``second`` as one Demos (episodes of ``second`` renumbered after
    ``first``'s; rewards and successes kept only when both have them; ``action_executed``
    kept when either has it, None counting as all True)."""

    def both(name: str) -> np.ndarray | None:
        a, b = getattr(first, name), getattr(second, name)
        return None if a is None or b is None else np.concatenate([a, b])

    def flags(demos: Demos) -> np.ndarray:
        executed = demos.action_executed
        return np.ones(len(demos), dtype=bool) if executed is None else executed

    _, second_index = np.unique(second.episode_index, return_inverse=True)
    _, first_index = np.unique(first.episode_index, return_inverse=True)
    return Demos(
        np.concatenate([first.observations, second.observations]),
        np.concatenate([first.actions, second.actions]),
        np.concatenate([first.next_observations, second.next_observations]),
        np.concatenate([first_index, second_index + first_index.max() + 1]),
        both("rewards"),
        both("successes"),
        None
        if first.action_executed is None and second.action_executed is None
        else np.concatenate([flags(first), flags(second)]),
    )


def new_learner(
    settings: DARTHyperparameters,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: torch.device,
) -> ImitationPolicy:
    """An untrained learner of ``settings.learner`` on ``device``, built with DART's shared
    settings (seed included) and ``learner_options``."""
    return policy_class(settings.learner)(
        observation_space, action_space, device=device, **settings.learner_kwargs()
    )


class DARTRun:
    """The DART algorithm of one :class:`DART` policy (``policy.run``).

    It holds what a run accumulates, the aggregated ``data`` and the ``history`` of rounds
    (neither is saved), and does a round's steps: collect noisy expert episodes under the
    policy's ``noise_covariance`` (:meth:`collect`), aggregate them (:meth:`aggregate`), build and train a
    fresh supervised learner on all data (:meth:`new_learner`), then deploy it in the policy
    with Sigma_{k+1} (:meth:`finish_round`). :meth:`retrain` is the last three for one run;
    :func:`learn_many_from_expert` runs the steps of K runs in lockstep.
    """

    def __init__(self, policy: DART) -> None:
        self.policy = policy
        self.data: Demos | None = None
        """Every labelled transition so far (initial demos and the noisy episodes)."""
        self.history: list[dict[str, float]] = []
        """One entry per iteration (see :meth:`DART.learn_from_expert`)."""

    def new_learner(self) -> ImitationPolicy:
        """An untrained learner on the policy's device, under DART's settings and seed."""
        policy = self.policy
        settings = cast(DARTHyperparameters, policy.hyperparameters)
        return new_learner(settings, policy.observation_space, policy.action_space, policy.device)

    def aggregate(self, new: Demos) -> tuple[Demos, np.ndarray | None]:
        """``(every transition so far plus new, Sigma)``: Sigma from the errors on ``new`` of
        the deployed learner (``noise_estimate="heldout"``, once a learner is trained), else
        None (it then comes from the retrained learner). Changes nothing: a round whose
        retraining fails leaves the data as they were."""
        policy = self.policy
        new.check_spaces(policy.observation_space, policy.action_space)
        heldout = policy.noise_estimate == "heldout" and policy.is_fitted
        sigma = policy.estimate_noise(new) if heldout else None
        return (new if self.data is None else concatenate_demos(self.data, new)), sigma

    def finish_round(
        self, learner: ImitationPolicy, data: Demos, new: Demos, sigma: np.ndarray | None
    ) -> None:
        """Adopt the aggregated ``data`` and deploy the ``learner`` retrained on them, with
        Sigma ``sigma`` (None: the learner's errors on ``new``)."""
        self.data = data
        self.policy.deploy(learner)
        self.policy.set_noise(self.policy.estimate_noise(new) if sigma is None else sigma)

    def retrain(self, new: Demos, **train_kwargs: Any) -> list[dict[str, float]]:
        """Aggregate ``new``, train a fresh learner on all data with ``train_kwargs`` (those of
        ``learn_from_demos``) and finish the round; returns the learner's training log."""
        data, sigma = self.aggregate(new)
        learner = self.new_learner()
        log = learner.learn_from_demos(data, **train_kwargs)
        self.finish_round(learner, data, new, sigma)
        return log

    def collect(
        self,
        make_env: Callable[[int], Any],
        expert: ExpertLike,
        sigma: np.ndarray,
        rng: np.random.Generator,
        env_seeds: Sequence[int],
    ) -> list[dict[str, np.ndarray]]:
        """One :func:`noisy_expert_episode` with noise N(0, ``sigma``) drawn from ``rng`` per
        seed of ``env_seeds``, each in a fresh ``make_env(seed)`` (closed after it)."""
        policy = self.policy
        episodes = []
        for env_seed in env_seeds:
            env = make_env(env_seed)
            try:
                check_spaces_match(
                    policy.observation_space,
                    policy.action_space,
                    env.observation_space,
                    env.action_space,
                    "make_env(seed)",
                )
                episodes.append(noisy_expert_episode(env, expert, sigma, rng, env_seed))
            finally:
                env.close()
        return episodes

    def record(
        self,
        iteration: int,
        sigma: np.ndarray,
        episodes: list[dict[str, np.ndarray]],
        log: list[dict[str, float]],
    ) -> None:
        """Append a round's :attr:`history` entry (``sigma``: the Sigma of its episodes)."""
        assert self.data is not None  # set by finish_round
        self.history.append(
            {
                "iteration": iteration,
                "noise_trace": float(np.trace(sigma)),
                "transitions": len(self.data),
                "expert_return": float(np.mean([e["rewards"].sum() for e in episodes])),
                "train_loss": float(log[-1]["loss"]),
                "next_noise_trace": float(self.policy.noise_covariance.trace()),
            }
        )


class DART(ImitationPolicy):
    """DART around a supervised learner; itself an sb3_decil policy (predict = the learner's).

    ``DART(observation_space, action_space, seed=0).learn_from_expert(make_env, expert)`` runs
    the noise-injection iterations; ``learn_from_demos(demos)`` adds expert demos as initial
    data (alone, it is iteration 0: the learner trained on them, and Sigma set from its errors).
    Hyperparameters in :class:`DARTHyperparameters`. The policy holds the deployed
    ``learner`` and the current noise covariance ``noise_covariance`` (act_dim, act_dim), what
    its checkpoint holds; its :class:`DARTRun` (``run``) holds the aggregated data and the
    history, which are not saved.
    """

    Hyperparameters = DARTHyperparameters
    # the settings' types, for the attributes that read them (``learner`` is the submodule)
    alpha: float | None
    noise_estimate: str
    noise_covariance: torch.Tensor  # a buffer (_build)

    # ------------------------------------------------------------------ method hooks
    def _build(self) -> None:
        self.register_buffer("noise_covariance", torch.zeros(self.act_dim, self.act_dim))
        # built where that buffer was: torch's default device (meta while a checkpoint's
        # layout is checked, so the layout lists the learner's tensors at no memory cost)
        device = self.noise_covariance.device
        settings = cast(DARTHyperparameters, self.hyperparameters)
        self.learner = new_learner(settings, self.observation_space, self.action_space, device)
        self.run = DARTRun(self)

    @property
    def data(self) -> Demos | None:
        """Every labelled transition so far (the run's :attr:`DARTRun.data`)."""
        return self.run.data

    @property
    def history(self) -> list[dict[str, float]]:
        """One entry per iteration (the run's :attr:`DARTRun.history`)."""
        return self.run.history

    def entries_allowed_infinite(self) -> frozenset[str]:
        """The learner's, under its ``learner.`` prefix."""
        return frozenset(f"learner.{name}" for name in self.learner.entries_allowed_infinite())

    def compute_loss(
        self, batch: TransitionBatch, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The learner's loss (batches normalized with the learner's statistics)."""
        return self.learner.compute_loss(batch, generator)

    def _act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.learner._act(obs)

    def _predict(
        self, observation: torch.Tensor | dict[str, torch.Tensor], deterministic: bool = False
    ) -> torch.Tensor:
        return self.learner._predict(observation, deterministic)

    # ------------------------------------------------------------------ deployment
    def deploy(self, learner: ImitationPolicy) -> None:
        """Make the trained ``learner`` (of the ``learner`` setting's class, on DART's device)
        the one DART predicts with; DART's normalizers copy its."""
        self.learner = learner
        self.obs_normalizer.load_state_dict(learner.obs_normalizer.state_dict())
        self.action_normalizer.load_state_dict(learner.action_normalizer.state_dict())

    def set_noise(self, sigma: np.ndarray) -> None:
        """Set the noise covariance (act_dim, act_dim) of the next round's episodes."""
        self.noise_covariance.copy_(torch.as_tensor(sigma, dtype=torch.float32))

    def estimate_noise(self, demos: Demos) -> np.ndarray:
        """The paper's Sigma_hat (act_dim, act_dim), raw action units squared: per episode of
        ``demos``, the mean over its steps of e e^T with e = label - predict(x) (actions
        clipped to the bounds), averaged over episodes; rescaled to trace alpha / T if
        ``alpha`` is set."""
        demos = as_demos(demos)
        demos.check_spaces(self.observation_space, self.action_space)
        predicted, _ = self.predict(demos.observations, deterministic=True)
        errors = (demos.actions - predicted).astype(np.float64)
        outer = errors[:, :, None] * errors[:, None, :]
        _, episode = np.unique(demos.episode_index, return_inverse=True)
        counts = np.bincount(episode).astype(np.float64)
        per_episode = np.zeros((len(counts), self.act_dim, self.act_dim))
        np.add.at(per_episode, episode, outer)
        sigma = (per_episode / counts[:, None, None]).mean(axis=0)
        if self.alpha is not None:
            trace = float(np.trace(sigma))
            sigma = sigma * (self.alpha / (counts.mean() * trace)) if trace > 0 else sigma * 0
        return sigma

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
    ) -> list[dict[str, float]]:
        """Add ``demos`` (expert episodes: Demos or imitation data) to the data, retrain the
        learner from scratch on all data, and set Sigma from the errors on ``demos`` (see
        ``noise_estimate``). Arguments as in
        :meth:`~sb3_decil.policies.base.ImitationPolicy.learn_from_demos`; returns the learner's
        training log."""
        demos = as_demos(demos)
        check_budget(n_epochs, gradient_steps, batch_size)
        return self.run.retrain(
            demos,
            n_epochs=n_epochs,
            batch_size=batch_size,
            val_demos=val_demos,
            seed=resolve_seed(self, seed),
            progress_bar=progress_bar,
            callback=callback,
            gradient_steps=gradient_steps,
        )

    def learn_from_expert(
        self,
        make_env: EnvFactory,
        expert: ExpertLike,
        n_iterations: int = 5,
        episodes_per_iteration: int = 2,
        seed: int | None = None,
        n_epochs: int | None = None,
        batch_size: int = 1024,
        progress_bar: bool = False,
        gradient_steps: int | None = None,
    ) -> list[dict[str, float]]:
        """Run ``n_iterations`` DART iterations with an interactive ``expert``.

        Args:
            make_env: seed -> a fresh Gymnasium env, a function without arguments or a
                Gymnasium id (as in ``evaluate_under_noise``); every episode gets its own env,
                reset with its seed.
            expert: a callable obs -> action or an SB3-style policy; seeded with ``seed``
                first when it has a ``seed`` method.
            n_iterations: rounds of (collect, aggregate, retrain, re-estimate Sigma).
            episodes_per_iteration: noisy expert episodes per round; the run queries
                ``n_iterations * episodes_per_iteration`` episodes of expert labels.
            seed: seeds episodes, noise and training (default: the policy's seed, else 0).
            n_epochs, batch_size, gradient_steps: the learner's training budget per round
                (default: 6000 gradient steps, as ``learn_from_demos``).
            progress_bar: a bar over iterations.

        One Ctrl-C stops the whole run (a warning): the policy keeps the learner of its last
        finished iteration.

        Returns:
            The new entries of :attr:`history`: ``iteration``, ``noise_trace`` (tr Sigma used
            for the episodes), ``transitions`` (data size after aggregation),
            ``expert_return`` (mean return of the noisy episodes), ``train_loss`` (the
            learner's last-epoch loss) and ``next_noise_trace`` (tr Sigma_{k+1}).
        """
        return learn_many_from_expert(
            [self],
            make_env,
            [expert],
            n_iterations,
            episodes_per_iteration,
            seeds=[seed],
            n_epochs=n_epochs,
            batch_size=batch_size,
            progress_bar=progress_bar,
            gradient_steps=gradient_steps,
        )[0]


# ---------------------------------------------------------------------------- K runs
def retrain_many(
    runs: Sequence[DARTRun],
    new: Sequence[Demos],
    budget: dict[str, Any],
    seeds: Sequence[int | None],
) -> list[list[dict[str, float]]]:
    """Each run's ``retrain(new[k], seed=seeds[k], **budget)`` (``budget``: ``n_epochs``,
    ``gradient_steps``, ``batch_size``); the K fresh learners train together
    (:func:`sb3_decil.trainer.learn_many`, equal up to float rounding) when there are several
    of one class and settings (seeds aside) and their aggregated data have equal sizes;
    otherwise one after another."""
    aggregated = [run.aggregate(data) for run, data in zip(runs, new, strict=True)]
    data = [all_data for all_data, _ in aggregated]
    learners = [run.new_learner() for run in runs]
    if (
        len(runs) > 1
        and len({(type(x), dataclasses.replace(x.hyperparameters, seed=None)) for x in learners})
        == 1
        and len({len(d) for d in data}) == 1
    ):
        logs = learn_many(learners, data, seeds=seeds, **budget)
    else:
        logs = [
            learner.learn_from_demos(d, seed=seed, **budget)
            for learner, d, seed in zip(learners, data, seeds, strict=True)
        ]
    for run, learner, (all_data, sigma), new_k in zip(runs, learners, aggregated, new, strict=True):
        run.finish_round(learner, all_data, new_k, sigma)
    return logs


def _check_dart_runs(policies: Any) -> list[DARTRun]:
    """The runs of ``policies``; ``TypeError`` unless it is a non-empty sequence of distinct
    DART objects."""
    if not isinstance(policies, Sequence):
        raise TypeError(f"policies must be a list of DART runs, got {type(policies).__name__}")
    if not policies:
        raise ValueError("policies is empty: pass at least one DART run")
    for policy in policies:
        if not isinstance(policy, DART):
            raise TypeError(f"every run must be a DART, got a {type(policy).__name__}")
    if len({id(policy) for policy in policies}) != len(policies):
        raise ValueError("a DART run appears twice among the runs")
    return [policy.run for policy in policies]


def learn_many_from_demos(
    policies: Sequence[DART],
    demos: Sequence[Demos | Any],
    n_epochs: int | None = None,
    batch_size: int = 1024,
    gradient_steps: int | None = None,
) -> list[list[dict[str, float]]]:
    """``policies[k].learn_from_demos(demos[k], n_epochs, batch_size, gradient_steps=)`` for K
    DART runs, their learners trained together where :func:`retrain_many` can; returns K
    logs."""
    runs = _check_dart_runs(policies)
    if isinstance(demos, Demos) or not isinstance(demos, Sequence):
        raise TypeError(
            "demos must be a list of K demo sets, one per DART run (the same demos for all: "
            f"[demos] * K), got {type(demos).__name__}"
        )
    if len(policies) != len(demos):
        raise ValueError(f"need one demo set per DART run, got {len(policies)} and {len(demos)}")
    demos = [as_demos(d) for d in demos]  # spaces: checked by aggregate before any training
    check_budget(n_epochs, gradient_steps, batch_size)
    budget = {"n_epochs": n_epochs, "gradient_steps": gradient_steps, "batch_size": batch_size}
    return retrain_many(runs, demos, budget, [p.seed for p in policies])


def learn_many_from_expert(
    policies: Sequence[DART],
    make_env: EnvFactory,
    experts: Sequence[ExpertLike],
    n_iterations: int = 5,
    episodes_per_iteration: int = 2,
    seeds: Sequence[int | None] | None = None,
    n_epochs: int | None = None,
    batch_size: int = 1024,
    progress_bar: bool = False,
    gradient_steps: int | None = None,
) -> list[list[dict[str, float]]]:
    """:meth:`DART.learn_from_expert` of K runs in lockstep, each with its own expert
    (``experts[k]``, seeded with its run's seed) and seed (None: the policy's, else 0); each
    iteration's K retrainings go through :func:`retrain_many`. Every run ends as its own
    ``learn_from_expert`` would leave it. Returns each run's new history entries."""
    runs = _check_dart_runs(policies)
    make_env = seeded_env_factory(make_env)
    n_iterations = positive_int("n_iterations", n_iterations)
    episodes_per_iteration = positive_int("episodes_per_iteration", episodes_per_iteration)
    seeds = [None] * len(policies) if seeds is None else list(seeds)
    if not len(policies) == len(experts) == len(seeds):
        raise ValueError(
            f"need one expert and one seed per DART run, got {len(policies)} runs, "
            f"{len(experts)} experts and {len(seeds)} seeds"
        )
    if len({id(expert) for expert in experts}) != len(experts):
        raise ValueError("each DART run needs its own expert object (experts may be seeded)")
    check_budget(n_epochs, gradient_steps, batch_size)
    budget = {"n_epochs": n_epochs, "gradient_steps": gradient_steps, "batch_size": batch_size}
    seeds = [
        (p.seed or 0) if s is None else cast(int, Hyperparameters(seed=s).seed)  # s, checked
        for p, s in zip(policies, seeds, strict=True)
    ]
    for expert, seed in zip(experts, seeds, strict=True):
        if hasattr(expert, "seed") and callable(expert.seed):
            expert.seed(seed)
    rngs = [np.random.default_rng(derived_seed(seed, 2**31)) for seed in seeds]
    starts = [len(run.history) for run in runs]
    interrupted = stop_on_interrupt(
        lambda: (
            f"DART interrupted after {len(runs[0].history) - starts[0]} of {n_iterations} "
            "iterations; each run keeps the learner of its last finished iteration"
        )
    )
    with interrupted:
        for k in tqdm(range(n_iterations), desc="DART", unit="iter", disable=not progress_bar):
            sigmas = [p.noise_covariance.cpu().numpy().astype(np.float64) for p in policies]
            episodes = [
                run.collect(
                    make_env,
                    expert,
                    sigma,
                    rng,
                    [
                        derived_seed(seed, (start + k) * episodes_per_iteration + i)
                        for i in range(episodes_per_iteration)
                    ],
                )
                for run, expert, sigma, rng, seed, start in zip(
                    runs, experts, sigmas, rngs, seeds, starts, strict=True
                )
            ]
            logs = retrain_many(runs, [_labelled_demos(e) for e in episodes], budget, seeds)
            for run, sigma, run_episodes, log, start in zip(
                runs, sigmas, episodes, logs, starts, strict=True
            ):
                run.record(start + k, sigma, run_episodes, log)
    return [run.history[start:] for run, start in zip(runs, starts, strict=True)]
