"""The lr schedule of clidd-train: cosine and step, warm-up, and what a resumed run does."""
from __future__ import annotations

import pytest

from clidd_ros.training.trainer import LrSegment, TrainConfig, lr_at, resumed_segment


def _cfg(**kwargs) -> TrainConfig:
    return TrainConfig(variant="A48", cache="unused", out="unused", **kwargs)


def test_cosine_decays_from_the_peak_to_one_percent():
    cfg = _cfg(lr=1e-3, warmup_iterations=0)
    segment = LrSegment(peak_lr=cfg.lr)
    assert lr_at(cfg, segment, 0.0, 0) == pytest.approx(1e-3)
    assert lr_at(cfg, segment, 0.5, 500) == pytest.approx((1e-3 + 1e-5) / 2)
    assert lr_at(cfg, segment, 1.0, 1000) == pytest.approx(1e-5)
    values = [lr_at(cfg, segment, p / 10, p) for p in range(11)]
    assert values == sorted(values, reverse=True)


def test_step_schedule_halves_per_third_and_warmup_ramps_linearly():
    cfg = _cfg(lr=2e-3, schedule="step", warmup_iterations=10)
    segment = LrSegment(peak_lr=cfg.lr)
    assert lr_at(cfg, segment, 0.0, 0) == pytest.approx(2e-4)  # 1/10 of the way up
    assert lr_at(cfg, segment, 0.2, 50) == pytest.approx(2e-3)
    assert lr_at(cfg, segment, 0.5, 100) == pytest.approx(1e-3)
    assert lr_at(cfg, segment, 0.9, 200) == pytest.approx(5e-4)


def _saved(cfg: TrainConfig, iteration: int, segment: LrSegment) -> dict:
    from dataclasses import asdict

    return {"iteration": iteration, "elapsed_s": 0.0, "progress": iteration / cfg.iterations,
            "lr_segment": asdict(segment)}


def test_an_interrupted_run_resumes_on_its_own_schedule():
    cfg = _cfg(iterations=1000, lr=1e-3)
    segment = LrSegment(peak_lr=1e-3)
    assert resumed_segment(cfg, _saved(cfg, 400, segment)) == segment


def test_an_extended_run_does_not_restart_at_the_initial_lr():
    """Going on from a finished 1000-iteration run to 2000 iterations: the old rule jumped back
    to the full lr, the new segment re-warms to a quarter of it and decays to the new end."""
    finished = _cfg(iterations=1000, lr=2e-3)
    state = _saved(finished, 1000, LrSegment(peak_lr=2e-3))
    extended = _cfg(iterations=2000, lr=2e-3)
    segment = resumed_segment(extended, state)
    assert segment == LrSegment(start_progress=0.5, start_iteration=1000, peak_lr=5e-4)
    after_warmup = lr_at(extended, segment, 0.5 + 100 / 2000, 1100)
    assert after_warmup <= 5e-4 + 1e-12
    assert lr_at(extended, segment, 1.0, 2000) == pytest.approx(5e-6)
    # a checkpoint from before schedules were saved: a new segment as well
    old = {"iteration": 1000, "elapsed_s": 0.0}
    assert resumed_segment(extended, old).peak_lr == pytest.approx(5e-4)


def test_an_unknown_schedule_is_refused(tmp_path):
    from clidd_ros.training.trainer import train

    with pytest.raises(ValueError, match="schedule must be one of"):
        train(TrainConfig(variant="A48", cache=str(tmp_path / "none.npz"),
                          out=str(tmp_path / "run"), schedule="linear"))
