"""`variant: auto` selection logic, with a fake clock and injected per-variant latencies."""
from __future__ import annotations

import json

import pytest

from clidd_ros import variant_select
from clidd_ros.model.config import PAPER_GFLOPS
from clidd_ros.variant_select import (
    PAPER_ORDER,
    VariantTiming,
    accuracy_order,
    budget_ms,
    choose,
    select_variant,
)

NO_MANIFEST = {"variants": {}}
KEY = "test-machine/cpu/torch/480x640"


class FakeMachine:
    """A clock and runners whose every call of variant V takes ``seconds[V]`` of fake time."""

    def __init__(self, seconds: dict[str, float]):
        self.seconds = seconds
        self.now = 0.0
        self.calls: dict[str, int] = {}

    def clock(self) -> float:
        return self.now

    def make_runner(self, variant: str):
        def run():
            self.calls[variant] = self.calls.get(variant, 0) + 1
            self.now += self.seconds[variant]
        return run


def linear_latencies(step_ms: float = 10.0) -> dict[str, float]:
    """A48 10 ms, N64 20 ms, T64 30 ms, ... (seconds)."""
    return {v: (i + 1) * step_ms / 1e3 for i, v in enumerate(PAPER_ORDER)}


def select(machine: FakeMachine, tmp_path, **kwargs):
    kwargs.setdefault("cache_path", tmp_path / "timings.json")
    return select_variant(make_runner=machine.make_runner, clock=machine.clock, key=KEY,
                          manifest=NO_MANIFEST, **kwargs)


def test_budget_between_two_variants_picks_the_slower_one_within_budget(tmp_path):
    machine = FakeMachine(linear_latencies())
    decision = select(machine, tmp_path, latency_budget_ms=35.0)
    assert decision.variant == "T64"  # 30 ms <= 35 ms < 40 ms (S64)
    assert decision.met
    assert [row.variant for row in decision.table] == list(PAPER_ORDER)
    assert decision.table[2].p90_ms == pytest.approx(30.0)
    # a variant over the budget stops after a warm-up and two calls (its p90 cannot meet it)
    assert {v: machine.calls[v] for v in PAPER_ORDER[3:]} == {v: 3 for v in PAPER_ORDER[3:]}
    assert machine.calls["T64"] == 1 + variant_select.RUNS_PER_VARIANT
    assert decision.order_source == "paper"


def test_no_order_of_speeds_is_assumed(tmp_path):
    """Accuracy order A48 < S64 < N64 < T64 < M64 ..., and S64 slower than N64 and T64: with a
    budget between them the most accurate variant that fits (T64) wins, not A48."""
    accuracy = {"A48": 70.0, "S64": 73.9, "N64": 74.0, "T64": 76.4, "M64": 76.5, "L64": 77.0,
                "G128": 77.5, "E128": 78.0, "U128": 79.0}
    synthetic = {"A48": 96.8, "S64": 98.4}  # MHA@3, 100.0 for the others: saturated
    manifest = {"variants": {v: {"real_metrics": {"pose": {"AUC@10": a}},
                                 "metrics": {"MHA@3": synthetic.get(v, 100.0)}}
                             for v, a in accuracy.items()}}
    seconds = {"A48": 0.010, "N64": 0.012, "T64": 0.014, "S64": 0.020, "M64": 0.030,
               "L64": 0.040, "G128": 0.080, "E128": 0.100, "U128": 0.200}
    machine = FakeMachine(seconds)
    decision = select_variant(make_runner=machine.make_runner, clock=machine.clock, key=KEY,
                              manifest=manifest, cache_path=tmp_path / "t.json",
                              latency_budget_ms=16.0)
    assert decision.order_source == "manifest real pose AUC@10"
    assert decision.order[:4] == ["A48", "S64", "N64", "T64"]
    assert (decision.variant, decision.met) == ("T64", True), decision.table_lines()


def test_a_cached_row_cut_short_is_timed_again_for_a_larger_budget(tmp_path):
    machine = FakeMachine(linear_latencies())
    select(machine, tmp_path, latency_budget_ms=35.0)  # S64 .. U128 stop after two calls
    again = FakeMachine(linear_latencies())
    decision = select(again, tmp_path, latency_budget_ms=55.0)
    assert again.calls.get("A48") is None  # complete rows come from the cache
    assert again.calls["M64"] == 1 + variant_select.RUNS_PER_VARIANT
    assert decision.variant == "M64"


def test_target_fps_sets_the_budget(tmp_path):
    decision = select(FakeMachine(linear_latencies()), tmp_path, target_fps=40.0)  # 25 ms
    assert decision.budget_ms == pytest.approx(25.0)
    assert decision.variant == "N64"


def test_impossible_budget_takes_the_fastest_and_says_so(tmp_path):
    decision = select(FakeMachine(linear_latencies()), tmp_path, latency_budget_ms=5.0)
    assert decision.variant == "A48"
    assert not decision.met
    assert "NOT met" in decision.reason and "A48" in decision.reason
    assert any("<- chosen" in line for line in decision.table_lines())
    json.dumps(decision.as_dict())  # diagnostics-ready


def test_choose_takes_fastest_even_when_it_is_not_least_accurate():
    table = [VariantTiming("N64", 9.0, 12.0, 5), VariantTiming("A48", 10.0, 15.0, 5)]
    variant, met, _ = choose(table, ["N64", "A48"], budget=5.0)
    assert (variant, met) == ("N64", False)
    variant, met, _ = choose(table, ["N64", "A48"], budget=20.0)
    assert (variant, met) == ("A48", True)  # most accurate in the given order


def test_cache_hit_avoids_retiming(tmp_path):
    first = FakeMachine(linear_latencies())
    decided = select(first, tmp_path, latency_budget_ms=35.0)
    assert not any(row.cached for row in decided.table)

    second = FakeMachine(linear_latencies())
    again = select(second, tmp_path, latency_budget_ms=35.0)
    assert second.calls == {}  # nothing timed
    assert again.variant == decided.variant == "T64"
    assert all(row.cached for row in again.table)
    assert again.elapsed_s == 0.0


def test_cache_is_per_key_and_a_corrupt_file_is_ignored(tmp_path):
    path = tmp_path / "timings.json"
    select(FakeMachine(linear_latencies()), tmp_path, latency_budget_ms=35.0)
    other = FakeMachine(linear_latencies())
    select_variant(make_runner=other.make_runner, clock=other.clock, key="another-size",
                   manifest=NO_MANIFEST, cache_path=path, latency_budget_ms=35.0)
    assert other.calls  # another key: timed again
    assert set(json.loads(path.read_text())["entries"]) == {KEY, "another-size"}

    path.write_text("{not json")
    corrupt = FakeMachine(linear_latencies())
    assert select(corrupt, tmp_path, latency_budget_ms=35.0).variant == "T64"
    assert corrupt.calls


def test_use_cache_false_always_times(tmp_path):
    select(FakeMachine(linear_latencies()), tmp_path, latency_budget_ms=35.0)
    machine = FakeMachine(linear_latencies())
    select(machine, tmp_path, latency_budget_ms=35.0, use_cache=False)
    assert machine.calls


@pytest.mark.parametrize("seconds", [
    {v: PAPER_GFLOPS[v] for v in PAPER_ORDER},  # grows like the paper's GFLOPs
    {v: 1.5 for v in PAPER_ORDER},  # every variant as slow
])
def test_time_limit_is_respected(tmp_path, seconds):
    machine = FakeMachine(seconds)
    decision = select(machine, tmp_path, latency_budget_ms=1e9, time_limit_s=10.0)
    assert machine.now <= 10.0
    assert decision.elapsed_s <= 10.0
    assert decision.met
    timed = [row.variant for row in decision.table]
    assert timed == list(PAPER_ORDER[:len(timed)])
    assert any("time limit" in note for note in decision.untimed)
    assert decision.variant == timed[-1]


def test_first_variant_is_always_timed_even_past_the_limit(tmp_path):
    machine = FakeMachine({v: 30.0 for v in PAPER_ORDER})
    decision = select(machine, tmp_path, latency_budget_ms=1e9, time_limit_s=10.0)
    assert [row.variant for row in decision.table] == ["A48"]
    assert decision.table[0].runs == 1


def test_manifest_accuracy_order_when_every_candidate_has_it():
    def pose(auc):
        return {"real_metrics": {"pose": {"AUC@10": auc}}, "metrics": {"MHA@3": 100.0}}

    manifest = {"variants": {"A48": pose(60.0), "N64": pose(55.0), "T64": pose(70.0),
                             "S64": {"metrics": {"MHA@3": 100.0}}}}
    order, source = accuracy_order(["T64", "A48", "N64"], manifest)
    assert order == ["N64", "A48", "T64"] and source == "manifest real pose AUC@10"
    order, source = accuracy_order(["T64", "A48", "N64", "S64"], manifest)
    assert order == ["A48", "N64", "T64", "S64"] and source == "paper"


def _versus(gains: dict[str, dict[str, float]]) -> dict:
    """A manifest whose files have the given paired-gain lower bounds (V over W)."""
    variants = {v: {"sha256": f"sha-{v}", "real_metrics": {"pose": {"AUC@10": 70.0}}}
                for v in PAPER_ORDER}
    for variant, over in gains.items():
        variants[variant]["real_metrics"]["pose"]["versus"] = {
            other: {"sha256": f"sha-{other}", "delta": low + 1.0, "interval": [low, low + 2.0]}
            for other, low in over.items()}
    return {"variants": variants}


def test_a_slower_variant_is_chosen_only_when_it_is_better_beyond_the_noise():
    timed = ("A48", "N64", "M64", "E128", "U128")
    table = [VariantTiming(v, 10.0 * (i + 1), 10.0 * (i + 1), 10) for i, v in enumerate(timed)]
    # N64 surely beats A48; U128 looks better than M64 but not beyond the noise; E128 surely
    # beats N64 but not M64: M64 is the fastest variant nothing slower surely beats.
    manifest = _versus({"N64": {"A48": 1.9}, "M64": {"A48": 3.4, "N64": -0.5},
                        "E128": {"N64": 0.6, "M64": -1.2}, "U128": {"M64": -0.3}})
    gains = variant_select.paired_gains(manifest)
    order = list(PAPER_ORDER)
    assert choose(table, order, 1e9, gains)[0] == "M64"
    assert "beyond the noise" in choose(table, order, 1e9, gains)[2]
    assert choose(table, order, 25.0, gains)[0] == "N64"  # M64 and slower out of budget
    assert choose(table, order, 15.0, gains)[0] == "A48"
    # without paired figures: the most accurate by the order, as before
    assert choose(table, order, 1e9)[0] == "U128"
    # a figure measured on a file that is no longer shipped does not count
    manifest["variants"]["A48"]["sha256"] = "sha-A48-retrained"
    assert "A48" not in variant_select.paired_gains(manifest).get("N64", {})


def test_the_accurate_preset_names_what_auto_puts_first_with_no_budget():
    from pathlib import Path

    import yaml

    from clidd_ros.model.weights import load_manifest

    manifest = load_manifest()
    gains = variant_select.paired_gains(manifest)
    assert gains, "the shipped manifest has no paired figures: run clidd-train record"
    shipped = [v for v in PAPER_ORDER if v in manifest["variants"]]
    # speed order: the paper's GFLOPs (what a CPU or GPU run ranks the same way)
    table = [VariantTiming(v, PAPER_GFLOPS[v], PAPER_GFLOPS[v], 10) for v in shipped]
    first = choose(table, shipped, float("inf"), gains)[0]
    path = Path(__file__).resolve().parents[1] / "config" / "presets" / "accurate.yaml"
    assert yaml.safe_load(path.read_text())["/**"]["ros__parameters"]["variant"] == first


def test_candidates_default_to_the_shipped_variants(tmp_path):
    manifest = {"variants": {"A48": {"sha256": "x"}, "N64": {"sha256": "y"}}}
    machine = FakeMachine(linear_latencies())
    decision = select_variant(make_runner=machine.make_runner, clock=machine.clock, key=KEY,
                              manifest=manifest, cache_path=tmp_path / "c.json",
                              latency_budget_ms=1e6)
    assert decision.order == ["A48", "N64"] and decision.variant == "N64"


def test_bad_requests_are_clear_errors():
    with pytest.raises(ValueError, match="target_fps"):
        budget_ms()
    with pytest.raises(ValueError, match="unknown variant"):
        accuracy_order(["A48", "Z99"], NO_MANIFEST)


def test_env_var_overrides_the_cache_file(tmp_path, monkeypatch):
    path = tmp_path / "env.json"
    monkeypatch.setenv("CLIDD_VARIANT_CACHE", str(path))
    machine = FakeMachine(linear_latencies())
    select_variant(make_runner=machine.make_runner, clock=machine.clock, key=KEY,
                   manifest=NO_MANIFEST, latency_budget_ms=15.0)
    assert KEY in json.loads(path.read_text())["entries"]


def test_real_extractors_on_a_small_image(tmp_path, monkeypatch):
    monkeypatch.setattr(variant_select, "RUNS_PER_VARIANT", 2)
    decision = select_variant(latency_budget_ms=1e6, device="cpu", backend="torch",
                              image_size=(100, 150), max_image_size=64,
                              candidates=["A48", "N64"],
                              cache_path=tmp_path / "real.json", manifest=NO_MANIFEST,
                              time_limit_s=600.0)  # a loaded CI machine must not matter
    assert decision.variant == "N64" and decision.met, decision.table_lines()
    assert "cpu/torch/32x64/" in decision.key  # the network size: capped, multiples of 32
    assert all(row.runs >= 1 and row.p90_ms > 0 for row in decision.table)


PRESETS = ("embedded_fast", "balanced", "accurate", "dense_nms_free")
AUTO_PARAMS = {"target_fps": float, "latency_budget_ms": float}


@pytest.mark.parametrize("name", PRESETS)
def test_presets_are_extractor_params_files(name):
    import math
    from pathlib import Path

    import yaml

    from clidd_ros.model.config import VARIANTS
    from clidd_ros.nodes.extractor_node import PARAMS

    path = Path(__file__).resolve().parents[1] / "config" / "presets" / f"{name}.yaml"
    params = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
    declared = {p.name: p for p in PARAMS}
    for key, value in params.items():
        if key in AUTO_PARAMS:
            assert isinstance(value, AUTO_PARAMS[key]), key
            continue
        assert key in declared, f"{name}: {key} is not an extractor parameter"
        default = declared[key].default
        assert type(value) is type(default), f"{name}: {key}={value!r} vs {default!r}"
        if declared[key].choices and key != "variant":
            assert value in declared[key].choices, f"{name}: {key}={value!r}"
    assert params["variant"] in (*VARIANTS, "auto")
    if params["variant"] == "auto":
        assert budget_ms(params.get("target_fps"), params.get("latency_budget_ms")) > 0
    assert math.isinf(params["score_threshold"])


class SlowStartMachine(FakeMachine):
    """A FakeMachine whose variants also cost ``build_s`` to build and a first (warm-up) call
    ``first_factor`` times a call: the lazy set-up a real new extractor pays."""

    def __init__(self, seconds, build_s: float, first_factor: float):
        super().__init__(seconds)
        self.build_s, self.first_factor = build_s, first_factor

    def make_runner(self, variant: str):
        self.now += self.build_s
        run = super().make_runner(variant)
        first = [True]

        def call():
            if first[0]:
                first[0] = False
                self.now += self.seconds[variant] * (self.first_factor - 1)
            run()
        return call


@pytest.mark.parametrize("gflops_per_s,build_s,first_factor", [(2, 0.3, 5.0), (4, 1.5, 3.0)])
def test_time_limit_holds_with_set_up_costs(tmp_path, gflops_per_s, build_s, first_factor):
    """Building a variant and its warm-up call count too: the rule that extrapolated two calls
    alone ended these at 11.4 s and 11.6 s."""
    machine = SlowStartMachine({v: PAPER_GFLOPS[v] / gflops_per_s for v in PAPER_ORDER},
                               build_s=build_s, first_factor=first_factor)
    decision = select(machine, tmp_path, latency_budget_ms=1e9, time_limit_s=10.0)
    assert machine.now <= 10.0, [(row.variant, row.runs) for row in decision.table]
    assert decision.elapsed_s <= 10.0
    assert any("time limit" in note for note in decision.untimed)


def test_progress_lines_say_when_timing_starts_and_each_variant(tmp_path):
    machine = FakeMachine(linear_latencies())
    lines: list[str] = []
    decision = select(machine, tmp_path, latency_budget_ms=35.0, image_size=(240, 320),
                      progress=lines.append)
    assert lines[0].startswith("variant auto: timing 9 variants at 320x240")
    assert "at most 10 s" in lines[0]
    assert [line.split()[2] for line in lines[1:]] == [row.variant for row in decision.table]
    assert lines[-1].endswith("(timed; 9 of 9)")
    lines.clear()
    select(machine, tmp_path, latency_budget_ms=35.0, image_size=(240, 320),
           progress=lines.append)  # the second start reads the cache
    assert all("(cache;" in line for line in lines[1:]), lines


def test_interrupted_timing_stops_between_calls_and_keeps_what_was_timed(tmp_path):
    machine = FakeMachine(linear_latencies())
    # Interrupted during N64's timing (after 12 of A48's 11 calls and 2 of N64's).
    with pytest.raises(variant_select.TimingInterrupted, match="after 1 of 9 variants"):
        select(machine, tmp_path, latency_budget_ms=1e9,
               interrupted=lambda: machine.calls.get("N64", 0) >= 3)
    assert machine.calls == {"A48": 1 + variant_select.RUNS_PER_VARIANT, "N64": 3}
    cache = json.loads((tmp_path / "timings.json").read_text())
    assert set(cache["entries"][KEY]) == {"A48", "N64"}
