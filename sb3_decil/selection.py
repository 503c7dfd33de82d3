"""Choose between policy configurations from the demos alone, by held-out action error.

No rollouts: each candidate is trained on all but ``val_episodes`` demo episodes and scored on
the held-out ones, e.g. to choose DeCIL's ``context_noise_std`` for a task.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_decil.data import Demos
from sb3_decil.data.demos import as_demos


@dataclass(frozen=True)
class Selection:
    """The candidate with the lowest held-out action error, every candidate's error, and (with
    ``refit``) the best candidate trained on all the demos, else None."""

    best: str
    errors: dict[str, float]
    policy: Any = None


def heldout_action_error(policy: Any, demos: Demos, action_scale: np.ndarray) -> float:
    """Mean squared error of ``policy.predict`` on ``demos``' observations against their actions,
    each action dim divided by ``action_scale`` (act_dim,) first: with the actions' std as the
    scale, 1 is as far off as always predicting their mean. Every observation is scored on its
    own, without a recurrent state: a DeCIL filter mode is scored as its one-step policy, so
    this cannot tell run-time modes of one training apart. Predictions are clipped to the
    action space, the demo actions are not. For discrete actions it is the share of
    observations whose predicted action differs from the demo's (``action_scale`` unused)."""
    actions, _ = policy.predict(demos.observations.astype(np.float32), deterministic=True)
    if demos.discrete_actions:
        return float(np.mean(actions != demos.actions))
    return float((((actions - demos.actions) / action_scale) ** 2).mean())


def select_by_heldout_error(
    candidates: Mapping[str, Callable[[], Any]],
    demos: Demos | Any,
    val_episodes: int = 2,
    seed: int | None = None,
    refit: bool = True,
    **learn_kwargs: Any,
) -> Selection:
    """Train ``candidates[name]()`` (an untrained policy) on ``demos`` (Demos or imitation
    data) less ``val_episodes`` held-out episodes and choose the one with the lowest
    :func:`~sb3_decil.selection.heldout_action_error` on those, scaled by each action dim's std
    over the training episodes (1 where that std is 0; discrete actions: the share of wrong
    actions). A non-finite error never wins; a tie goes to the first candidate. ``seed`` draws
    the held-out episodes (None: the last ones, :meth:`~sb3_decil.data.demos.Demos.split`);
    each candidate's own ``seed`` sets its training. With ``refit`` (default) a fresh build of
    the chosen one is trained on all of ``demos`` and returned as ``Selection.policy``.
    ``learn_kwargs`` go to every ``learn_from_demos`` (e.g. ``n_epochs``). Raises ValueError
    without candidates, DemosError unless 1 <= ``val_episodes`` < the number of episodes, and
    TypeError, before any training, for candidates that are no mapping or a candidate that
    cannot be called without arguments (a policy, or a class that needs its spaces); later
    TypeError for one that builds no policy (nothing with ``learn_from_demos`` and
    ``predict``) or one built or trained before (the same object twice, fitted normalizers),
    and ValueError when no candidate's error is finite."""
    if not isinstance(candidates, Mapping):
        raise TypeError(
            f"candidates must map names to builders, e.g. {{'bc': lambda: BC(...)}}, got "
            f"{type(candidates).__name__}"
        )
    if not candidates:
        raise ValueError("select_by_heldout_error needs at least one candidate")
    for name, build in candidates.items():
        _check_callable_without_arguments(name, build)
    demos = as_demos(demos)
    train, held_out = demos.split(val_episodes, seed=seed)
    std = train.actions.std(axis=0)
    scale = np.where(std > 0, std, 1.0)
    errors: dict[str, float] = {}
    built: list[Any] = []
    for name in candidates:
        policy = _trained(candidates, name, train, learn_kwargs, built)
        errors[name] = heldout_action_error(policy, held_out, scale)
    if not any(np.isfinite(error) for error in errors.values()):
        raise ValueError(f"no candidate has a finite held-out action error: {errors}")
    best = min(errors, key=lambda name: errors[name] if np.isfinite(errors[name]) else np.inf)
    policy = _trained(candidates, best, demos, learn_kwargs, built) if refit else None
    return Selection(best=best, errors=errors, policy=policy)


def _check_callable_without_arguments(name: str, build: Any) -> None:
    """TypeError unless ``build()`` is a valid call (a policy or ``DeCIL`` itself is not)."""
    try:
        inspect.signature(build).bind()
    except ValueError:  # no signature to check (a builtin): its call will tell
        return
    except TypeError as error:
        what = f"the class {build.__name__}" if isinstance(build, type) else type(build).__name__
        raise TypeError(
            f"candidate {name!r} is {what}, which cannot be called without arguments: pass "
            "a function that returns an untrained policy, e.g. "
            "functools.partial(DeCIL, obs_space, act_space)"
        ) from error


def _trained(
    candidates: Mapping[str, Callable[[], Any]],
    name: str,
    demos: Demos,
    learn_kwargs: Mapping[str, Any],
    built: list[Any],
) -> Any:
    """A fresh build of ``candidates[name]`` trained on ``demos`` and appended to ``built`` (the
    policies built so far); TypeError if it is no policy, or not fresh."""
    policy = candidates[name]()
    if not (hasattr(policy, "learn_from_demos") and hasattr(policy, "predict")):
        raise TypeError(
            f"candidate {name!r} built a {type(policy).__name__}, not a policy with "
            "learn_from_demos and predict (pass a function that returns an untrained policy)"
        )
    normalizer = getattr(policy, "obs_normalizer", None)
    if any(policy is other for other in built) or bool(getattr(normalizer, "fitted", False)):
        raise TypeError(
            f"candidate {name!r} returned a policy that was built or trained before: each call "
            "must build a fresh, untrained one (its held-out episodes must be unseen)"
        )
    built.append(policy)
    policy.learn_from_demos(demos, **learn_kwargs)
    return policy
