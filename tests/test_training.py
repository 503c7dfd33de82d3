"""The generic training loop: optimizers, seeding, validation, callbacks, denormal flushing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from sb3_decil.data import TransitionBatch
from sb3_decil.errors import TrainingDivergedError
from sb3_decil.training import TrainingHooks, _flush_denormal_enabled, flush_denormal, train
from tests.helpers import random_batch


def _regression(seed: int = 0):
    torch.manual_seed(seed)
    model = nn.Linear(4, 2)

    def loss_fn(batch: TransitionBatch, generator: torch.Generator):
        loss = ((model(batch.obs) - batch.act) ** 2).mean()
        return loss, {"loss": loss}

    return model, loss_fn


def test_every_optimizer_steps_and_the_loss_falls():
    model, loss_fn = _regression()
    data = random_batch(n=256)
    data = TransitionBatch(data.obs, data.obs[:, :2] * 2.0, data.next_obs)
    weight = torch.optim.SGD([model.weight], lr=0.1)
    bias = torch.optim.SGD([model.bias], lr=0.1)
    before = model.bias.detach().clone()
    log = train(model, loss_fn, [weight, bias], data, data, n_epochs=30, batch_size=64)
    assert not torch.equal(before, model.bias)
    assert log[-1]["loss"] < 0.1 * log[0]["loss"]
    assert log[-1]["steps"] == 30 * 4 and "val_loss" in log[-1]
    assert not model.training


def test_seed_controls_batch_order():
    data = random_batch(n=100)
    results = []
    for seed in (0, 0, 1):
        model, loss_fn = _regression()
        train(
            model,
            loss_fn,
            [torch.optim.SGD(model.parameters(), lr=0.05)],
            data,
            n_epochs=2,
            batch_size=7,
            seed=seed,
        )
        results.append(model.weight.detach().clone())
    assert torch.equal(results[0], results[1]) and not torch.equal(results[0], results[2])


def test_callback_stops_and_bad_arguments_raise():
    model, loss_fn = _regression()
    optimizers = [torch.optim.SGD(model.parameters(), lr=0.01)]
    data = random_batch(n=32)
    log = train(
        model, loss_fn, optimizers, data, n_epochs=10, callback=lambda entry: entry["epoch"] < 3
    )
    assert len(log) == 3
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1"):
        train(model, loss_fn, optimizers, data, batch_size=0)
    with pytest.raises(ValueError, match="n_epochs must be an integer >= 1"):
        train(model, loss_fn, optimizers, data, n_epochs=0)


def test_flush_denormal_restores_the_previous_setting():
    torch.set_flush_denormal(True)
    try:
        with flush_denormal():
            assert _flush_denormal_enabled()
        assert _flush_denormal_enabled()  # restored to on, not reset to off
    finally:
        torch.set_flush_denormal(False)
    with flush_denormal():
        assert _flush_denormal_enabled()
    assert not _flush_denormal_enabled()


class _RecordingHooks(TrainingHooks):
    """Records every event; stops after ``stop_at`` steps; evaluates the model each step."""

    def __init__(self, model: nn.Module, stop_at: int | None = None) -> None:
        self.model, self.stop_at, self.events = model, stop_at, []

    def on_training_start(self, info):
        self.events.append(("start", info["total_steps"], info["steps_per_epoch"]))

    def on_epoch_start(self, epoch):
        self.events.append(("epoch", epoch))

    def on_step(self, steps, parts):
        assert self.model.training  # back in training mode after the previous hook's eval
        self.model.train(False)  # as an evaluation inside a hook would
        self.events.append(("step", steps, sorted(parts)))
        return self.stop_at is None or steps < self.stop_at

    def on_epoch_end(self, entry):
        self.events.append(("end", entry["epoch"], entry["steps"]))

    def on_training_end(self):
        self.events.append(("done",))


def test_hooks_see_every_step_and_epoch_in_order():
    model, loss_fn = _regression()
    hooks = _RecordingHooks(model)
    data = random_batch(n=10)
    optimizers = [torch.optim.SGD(model.parameters(), lr=0.01)]
    log = train(model, loss_fn, optimizers, data, n_epochs=2, batch_size=4, callback=hooks)
    assert [e[:2] for e in hooks.events] == [
        ("start", 6), ("epoch", 1), ("step", 1), ("step", 2), ("step", 3), ("end", 1),
        ("epoch", 2), ("step", 4), ("step", 5), ("step", 6), ("end", 2), ("done",),
    ]  # fmt: skip
    assert hooks.events[0][2] == 3 and hooks.events[2][2] == ["loss"]
    assert log[-1]["steps"] == 6 and not model.training


def test_a_step_hook_stops_mid_epoch_and_the_partial_epoch_is_logged():
    model, loss_fn = _regression()
    hooks = _RecordingHooks(model, stop_at=4)
    data = random_batch(n=10)
    optimizers = [torch.optim.SGD(model.parameters(), lr=0.01)]
    log = train(model, loss_fn, optimizers, data, data, n_epochs=5, batch_size=4, callback=hooks)
    assert [entry["steps"] for entry in log] == [3, 4]
    assert "val_loss" in log[-1]  # the last entry is validated, as at a normal end
    assert hooks.events[-1] == ("done",) and ("end", 2, 4) not in hooks.events


@pytest.mark.parametrize("stop_at_step", [None, 7])
def test_the_progress_bar_counts_the_epochs_that_ran_when_training_stops(stop_at_step, capsys):
    # stopped by an epoch callback after epoch 2 of 5, or by a step hook in epoch 3 (step 7)
    model, loss_fn = _regression()
    data = random_batch(n=10)
    optimizers = [torch.optim.SGD(model.parameters(), lr=0.01)]
    callback = (
        (lambda entry: entry["epoch"] < 2)
        if stop_at_step is None
        else _RecordingHooks(model, stop_at=stop_at_step)
    )
    log = train(
        model, loss_fn, optimizers, data, n_epochs=5, batch_size=4, callback=callback,
        progress_bar=True,
    )  # fmt: skip
    ran = len(log)
    assert ran == (2 if stop_at_step is None else 3)
    assert f"| {ran}/5 " in capsys.readouterr().err.split("\r")[-1]


def test_a_callback_of_the_wrong_type_is_refused():
    model, loss_fn = _regression()
    before = model.weight.detach().clone()
    with pytest.raises(TypeError, match="callback must be a function"):
        train(model, loss_fn, [torch.optim.SGD(model.parameters())], random_batch(), callback=3)
    assert torch.equal(before, model.weight)


def test_a_diverging_loss_stops_with_a_named_error_and_keeps_the_last_finite_weights():
    model, _ = _regression()
    data = random_batch(n=64)
    calls = {"n": 0}

    def loss_fn(batch, generator):
        calls["n"] += 1
        loss = ((model(batch.obs) - batch.act) ** 2).mean()
        if calls["n"] > 3:  # the 4th step (epoch 4 with one batch per epoch) blows up
            loss = loss * float("inf")
        return loss, {"loss": loss}

    optimizer = torch.optim.SGD(model.parameters(), lr=0.01)
    seen = []
    # the loss at epoch 3's weights (epoch 4's first batch) is not finite: epoch 2's are kept
    with pytest.raises(
        TrainingDivergedError, match="in epoch 4; the model keeps the weights of epoch 2"
    ):
        train(
            model,
            loss_fn,
            [optimizer],
            data,
            n_epochs=10,
            batch_size=64,
            callback=lambda e: seen.append({k: v.clone() for k, v in model.state_dict().items()}),
        )
    assert torch.isfinite(model.weight).all()
    assert torch.equal(model.weight, seen[-2]["weight"])  # the weights after epoch 2
    assert not model.training


def test_after_a_divergence_the_kept_weights_are_ones_whose_loss_was_finite():
    # epoch 4's first batch is finite at epoch 3's weights, its second one blows up: epoch 3's
    # weights are kept; where the very first batch of an epoch blows up they are not
    for blow_up_at, kept in ((8, 3), (7, 2)):  # two batches per epoch: step 7 opens epoch 4
        model, _ = _regression()
        calls = {"n": 0}

        def loss_fn(batch, generator, model=model, calls=calls, blow_up_at=blow_up_at):
            calls["n"] += 1
            loss = ((model(batch.obs) - batch.act) ** 2).mean()
            if calls["n"] >= blow_up_at:
                loss = loss * float("nan")
            return loss, {"loss": loss}

        seen = []
        with pytest.raises(TrainingDivergedError, match=f"keeps the weights of epoch {kept},"):
            train(
                model,
                loss_fn,
                [torch.optim.SGD(model.parameters(), lr=0.01)],
                random_batch(n=64),
                n_epochs=10,
                batch_size=32,
                callback=lambda e, model=model, seen=seen: seen.append(
                    model.weight.detach().clone()
                ),
            )
        assert torch.equal(model.weight, seen[kept - 1])


def test_counts_must_be_integers():
    model, loss_fn = _regression()
    optimizers = [torch.optim.SGD(model.parameters(), lr=0.01)]
    for bad in (2.5, True, "3"):
        with pytest.raises(ValueError, match="n_epochs must be an integer"):
            train(model, loss_fn, optimizers, random_batch(n=8), n_epochs=bad)
    train(
        model, loss_fn, optimizers, random_batch(n=8), n_epochs=np.int64(1), batch_size=np.int32(4)
    )


def test_a_gradient_budget_of_whole_epochs_trains_as_those_epochs():
    runs = []
    data = random_batch(n=64)
    for budget in ({"n_epochs": 3}, {"gradient_steps": 3 * 4}):
        model, loss_fn = _regression()
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
        log = train(model, loss_fn, [optimizer], data, batch_size=16, seed=0, **budget)
        runs.append((log, model.state_dict()))
    (epochs_log, epochs_weights), (steps_log, steps_weights) = runs
    assert epochs_log == steps_log and [e["steps"] for e in steps_log] == [4, 8, 12]
    for name, tensor in epochs_weights.items():
        assert torch.equal(tensor, steps_weights[name]), name
