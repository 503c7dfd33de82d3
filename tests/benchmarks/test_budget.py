"""The budget study: a checkpoint is the run of that budget, the sufficiency rule, and the
committed report regenerated from the committed cells (its run path is the shared runner's and
``metaworld_setup``'s, tested with the MetaWorld study; ``run --quick`` is its ~1 min smoke)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from benchmarks import budget
from benchmarks.common import RESULTS
from sb3_decil import BC, DeCIL, Demos
from tests.helpers import TINY, box_space


def _demos(n: int = 96) -> Demos:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    actions = np.tanh(obs[:, :2] + 0.1 * rng.normal(size=(n, 2))).astype(np.float32)
    return Demos.from_arrays(obs, actions, obs + 0.1, np.repeat(np.arange(4), n // 4))


def _snapshot(policy) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


@pytest.mark.parametrize("cls", [BC, DeCIL])
def test_each_checkpoint_holds_the_weights_of_a_run_of_that_budget(cls):
    demos, obs = _demos(), np.zeros(3)
    policy = cls(box_space(3), box_space(2), seed=3, **TINY)
    seen = {}

    def evaluate_at(steps):
        seen[steps] = _snapshot(policy)
        policy.predict(obs)  # evaluation puts the policy in eval mode; training goes on
        return {"clean": steps}

    results, _ = budget.train_with_checkpoints(policy, demos, (2, 5, 7), evaluate_at)
    # 96 transitions, one batch (of at most 1024) per epoch
    assert [(r["epoch"], r["steps"], r["clean"]) for r in results] == [
        (2, 2, 2),
        (5, 5, 5),
        (7, 7, 7),
    ]
    for epochs in (2, 5):
        alone = cls(box_space(3), box_space(2), seed=3, **TINY)
        alone.learn_from_demos(demos, n_epochs=epochs)
        for name, tensor in _snapshot(alone).items():
            assert torch.equal(tensor, seen[epochs][name]), (epochs, name)
    # and training went on between the checkpoints
    assert any(not torch.equal(seen[2][name], seen[7][name]) for name in seen[2])


def test_checkpoints_stop_at_each_methods_budget():
    assert budget.checkpoints("BC", quick=False)[-1] == budget.FULL_EPOCHS
    assert budget.checkpoints("DiffusionPolicy-3x", quick=False)[-1] == 3 * budget.FULL_EPOCHS
    assert budget.checkpoints("DeCIL", quick=True) == budget.QUICK_EPOCHS


def test_smallest_sufficient_budget_is_the_first_within_one_se_of_the_full_budget():
    # full budget 6000: 100 +- 3; within one SE of the difference (hypot(3, 4) = 5) is >= 95
    curve = {375: (50.0, 4.0, 3), 1500: (94.0, 4.0, 3), 3000: (96.0, 4.0, 3), 6000: (100.0, 3.0, 3)}
    assert budget.smallest_sufficient(curve, 6000) == 3000
    curve[1500] = (95.0, 4.0, 3)
    assert budget.smallest_sufficient(curve, 6000) == 1500
    assert budget.smallest_sufficient(curve, 12000) is None
    assert budget.smallest_sufficient(curve) == 1500  # default: the last point, 6000


def test_points_average_seeds_and_combine_their_sems():
    row = {"mean_return": 10.0, "sem_return": 3.0}
    cells = [
        {
            "cell": {"task": "t", "method": "BC"},
            "checkpoints": [
                {
                    "epoch": 1,
                    "steps": 4,
                    "clean": dict(row, mean_return=m),
                    budget.EVALUATIONS[1]: row,
                }
            ],
        }
        for m in (10.0, 20.0)
    ]
    table = budget.points(cells)
    assert table[("t", "BC", "clean", 4)] == pytest.approx((15.0, np.sqrt(18) / 2, 2))


def test_committed_report_is_what_the_committed_cells_give(tmp_path):
    if not (budget.DEFAULT_OUT / "cells").exists():
        pytest.skip("no budget cells committed yet")
    shutil.copytree(budget.DEFAULT_OUT / "cells", tmp_path / "cells")
    budget.write_report(tmp_path)
    for name in ("budget.md", "budget.csv"):
        assert (tmp_path / name).read_text() == (RESULTS / name).read_text(), name
