"""The speed report's derived rows: the predict overhead breakdown and the peak RSS probe
(the timed rows are measured by ``python -m benchmarks.speed``; the reproduction's process
time is tested in ``test_reproduce.py``)."""

from __future__ import annotations

from benchmarks import speed


def test_breakdown_shares_add_up_to_the_overhead_of_predict():
    t = {"BC": 100e-6, "raw BC": 50e-6, "BC input checks": 10e-6, "BC normalizers": 15e-6}
    rows = speed._breakdown_rows(t)
    assert [r["ratio"] for r in rows] == ["0.20", "0.30", "0.50"]
    assert [r["ours"] for r in rows] == ["10 us", "15 us", "25 us"]


def test_peak_rss_sees_a_new_allocation():
    import numpy as np

    before = speed.peak_rss_kib()
    # an array as large as the peak so far plus 40 MiB (ones: its pages are touched), so the new
    # peak is at least 40 MiB above the old one whatever else the process holds
    block = np.ones((before * 1024 + 40 * 2**20) // 8)
    assert speed.peak_rss_kib() - before > 30 * 1024
    del block


def test_the_metaworld_timings_use_the_shared_demo_cache(monkeypatch):
    # the cache of benchmarks/data/metaworld/, as the other studies' (not a metaworld/metaworld/)
    from pathlib import Path

    import numpy as np

    from benchmarks.common import DATA_DIR
    from sb3_decil import Demos
    from sb3_decil.envs import metaworld

    asked = []

    def fake_collect(task, n_episodes, seed, data_dir=None):
        asked.append(metaworld.demo_cache_path(task, n_episodes, seed, data_dir))
        return Demos.from_arrays(
            np.zeros((4, 39), np.float32),
            np.zeros((4, 4), np.float32),
            np.zeros((4, 39), np.float32),
        )

    monkeypatch.setattr(metaworld, "collect_metaworld_demos", fake_collect)
    assert len(speed.metaworld_demos(10)) == 10
    assert asked == [Path(DATA_DIR) / "metaworld" / f"{speed.TASK}_n3_seed0.npz"]


def test_the_numpy_floor_computes_what_bc_predict_does():
    import numpy as np
    from gymnasium import spaces

    from sb3_decil import BC, Demos

    rng = np.random.default_rng(0)
    demos = Demos.from_arrays(
        rng.normal(3, 2, (50, 5)).astype(np.float32),
        rng.uniform(-2, 2, (50, 2)).astype(np.float32),
        rng.normal(3, 2, (50, 5)).astype(np.float32),
    )
    bc = BC(
        spaces.Box(-np.inf, np.inf, (5,), np.float32),
        spaces.Box(-0.2, 0.2, (2,), np.float32),
        hidden_dim=16,
        n_layers=3,
        seed=0,
    )
    bc.learn_from_demos(demos, gradient_steps=2)
    floor = speed.numpy_predict(bc)
    for obs in rng.normal(3, 6, (20, 5)):
        expected = bc.predict(obs, deterministic=True)[0]
        np.testing.assert_allclose(floor(obs), expected, atol=1e-6)
    assert (np.abs([floor(obs) for obs in rng.normal(3, 6, (20, 5))]) == np.float32(0.2)).any()


def test_the_timings_count_cpu_time_not_waiting():
    import time

    def busy() -> None:
        end = time.thread_time() + 2e-3
        while time.thread_time() < end:
            pass

    t = speed.median_times({"sleep": lambda: time.sleep(2e-3), "busy": busy}, repeats=3, number=2)
    assert t["sleep"] < 0.5e-3 < 2e-3 <= t["busy"] < 20e-3


def test_the_start_up_floor_process_imports_no_torch():
    import subprocess
    import sys

    statement = speed.STARTUP_IMPORTS["floor"] + "; import sys; assert 'torch' not in sys.modules"
    done = subprocess.run(
        [sys.executable, "-c", speed.STARTUP_MEASURE.format(statement)],
        capture_output=True,
        text=True,
        check=True,
    )
    seconds, kib = done.stdout.split()
    assert float(seconds) > 0 and int(kib) > 0


def test_the_subnormal_adam_step_computes_on_subnormals_unless_flushed():
    import numpy as np
    import torch
    from gymnasium import spaces

    box = spaces.Box(-1, 1, (3,), np.float32)
    step = speed.subnormal_adam_step((box, box))
    smallest_normal = torch.finfo(torch.float32).tiny
    kept = [s["exp_avg_sq"] for s in step(False).state.values()]
    assert all(((v > 0) & (v < smallest_normal)).all() for v in kept)
    flushed = [s["exp_avg_sq"] for s in step(True).state.values()]
    assert all((v == 0).all() for v in flushed)
    assert bool(torch.tensor([1e-39])[0] != 0)  # the setting is restored after the step
