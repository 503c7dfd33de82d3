"""select_by_heldout_error: trains each candidate on the split, scores the held-out episodes."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_decil import BC, Demos, DemosError
from sb3_decil.selection import heldout_action_error, select_by_heldout_error
from tests.helpers import INTERSECTION_NETWORK, assert_same_training


def _bc(env, learning_rate: float):
    return lambda: BC(
        env.observation_space, env.action_space, seed=0, learning_rate=learning_rate,
        **INTERSECTION_NETWORK,
    )  # fmt: skip


def test_picks_the_trained_candidate_over_an_untrained_one(intersection_env, intersection_demos):
    # the frozen candidate comes first: a selection that ignored the errors would return it
    candidates = {"frozen": _bc(intersection_env, 1e-12), "trained": _bc(intersection_env, 1e-3)}
    selection = select_by_heldout_error(candidates, intersection_demos, seed=3, n_epochs=300)
    assert selection.best == "trained"
    # refit: a fresh build of the chosen candidate, trained on all the demos
    on_all = candidates["trained"]()
    on_all.learn_from_demos(intersection_demos, n_epochs=300)
    assert_same_training(selection.policy, on_all)
    assert selection.errors["trained"] < 0.5 * selection.errors["frozen"]
    # the errors are those of the policies trained on the split, on its held-out episodes
    train, held_out = intersection_demos.split(2, seed=3)
    policy = candidates["trained"]()
    policy.learn_from_demos(train, n_epochs=300)
    expected = heldout_action_error(policy, held_out, train.actions.std(axis=0))
    assert selection.errors["trained"] == pytest.approx(expected, rel=1e-6)
    assert expected != pytest.approx(
        heldout_action_error(policy, train, train.actions.std(axis=0)), rel=1e-3
    )


def test_an_action_dim_without_spread_is_scored_in_raw_units(intersection_env, intersection_demos):
    actions = intersection_demos.actions.copy()
    actions[:, 1] = 0.25  # constant in the demos: its std is 0
    demos = Demos(
        intersection_demos.observations, actions, intersection_demos.next_observations,
        intersection_demos.episode_index,
    )  # fmt: skip
    selection = select_by_heldout_error(
        {"bc": _bc(intersection_env, 1e-3)}, demos, refit=False, n_epochs=5
    )
    assert np.isfinite(selection.errors["bc"]) and selection.policy is None


def test_bad_arguments_raise_named_errors(intersection_demos):
    with pytest.raises(ValueError, match="at least one candidate"):
        select_by_heldout_error({}, intersection_demos)
    with pytest.raises(DemosError, match="val_episodes"):
        select_by_heldout_error({"bc": lambda: None}, intersection_demos, val_episodes=10)
    with pytest.raises(TypeError, match="candidate 'bc' built a NoneType"):
        select_by_heldout_error({"bc": lambda: None}, intersection_demos)
    with pytest.raises(TypeError, match="demos must be"):
        select_by_heldout_error({"bc": lambda: None}, {"obs": [1.0]})
    with pytest.raises(DemosError, match="val_episodes must be an int, got 1.5"):
        select_by_heldout_error({"bc": lambda: None}, intersection_demos, val_episodes=1.5)
    with pytest.raises(TypeError, match="candidates must map names to builders"):
        select_by_heldout_error([lambda: None], intersection_demos)


def test_a_policy_built_or_trained_before_is_refused(intersection_env, intersection_demos):
    # a trained policy has seen the held-out episodes: its error would be no held-out error
    trained = _bc(intersection_env, 1e-3)()
    trained.learn_from_demos(intersection_demos, n_epochs=1)
    with pytest.raises(TypeError, match="candidate 'pretrained' returned a policy that was"):
        select_by_heldout_error({"pretrained": lambda: trained}, intersection_demos)
    # the same untrained object for two candidates: the second would be trained twice
    shared = _bc(intersection_env, 1e-3)()
    with pytest.raises(TypeError, match="candidate 'b' returned a policy that was built"):
        select_by_heldout_error(
            {"a": lambda: shared, "b": lambda: shared}, intersection_demos, n_epochs=1
        )


def test_a_candidate_that_is_no_builder_is_rejected_before_any_training(
    intersection_env, intersection_demos
):
    trained = []

    def first():
        trained.append("first")
        return BC(intersection_env.observation_space, intersection_env.action_space)

    built = BC(intersection_env.observation_space, intersection_env.action_space)
    # the class itself needs its spaces; a built policy is no builder
    for wrong, named in ((BC, "the class BC"), (built, "BC")):
        with pytest.raises(TypeError, match=f"candidate 'wrong' is {named}, which cannot be call"):
            select_by_heldout_error({"first": first, "wrong": wrong}, intersection_demos)
    assert trained == []


def test_a_candidate_whose_error_is_not_finite_is_never_chosen(
    intersection_env, intersection_demos
):
    class Diverged:  # a policy whose training blew up: NaN actions
        def learn_from_demos(self, demos, **kwargs):
            pass

        def predict(self, observation, deterministic=True):
            return np.full((len(observation), 2), np.nan), None

    candidates = {"diverged": Diverged, "trained": _bc(intersection_env, 1e-3)}
    selection = select_by_heldout_error(candidates, intersection_demos, refit=False, n_epochs=50)
    assert np.isnan(selection.errors["diverged"]) and selection.best == "trained"
    with pytest.raises(ValueError, match="no candidate has a finite held-out action error"):
        select_by_heldout_error({"diverged": Diverged}, intersection_demos)
