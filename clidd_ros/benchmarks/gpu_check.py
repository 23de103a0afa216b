"""The fused kernels on a GPU, within a time budget (``python -m clidd_ros.tools.gpu_check``).

Needs torch with CUDA and triton only (no pytest, numpy or matplotlib). Steps, each skipped
once the budget is spent, every figure written to DIR/gpu_check.json as it is measured:

1. ``correctness``: explicit blocks (no autotuner), A48 / T64 / L64 / U128 on 480x640 maps,
   batch 2, N = 1, 33 and 1000 (border keypoints first), U128 with 2 x 16,384 keypoints,
   L64 with every descriptor configuration, channels-last maps; fp16 maps for T64 and U128;
   max |fused - torch| <= 1e-4 (fp16: 5e-3) with torch's TF32 off.
2. ``backward``: gradients of every input against torch autograd (A48, 2 x 300 keypoints).
3. ``autotune``: U128 and A48 at N = 4096 through the autotuner: each configuration's time
   (triton's ``configs_timings``), the chosen one, the wall time of the first call.
4. ``self_test``: the extractor's start-up self-test (fused vs torch on the model's head)
   for A48 and U128.
5. ``speed``: fused (autotuned) vs unfused vs chunked at N = 1024, 4096 and 16384 for A48
   and U128: median of CUDA-event timings and peak memory, and the two GPU bars (U128 fused
   >= 2x unfused at N = 4096; A48 fused keypoints/s at N = 16384 >= 50 % of N = 1024).

Exit 0: every correctness check held (bars are reported, not asserted); 1: one failed or a
step raised; 3: no CUDA device (nothing run). ``--smoke`` runs the same code on the CPU under
TRITON_INTERPRET=1 with small inputs and CPU timers (CI), skipping the autotuner step.
"""
from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from pathlib import Path

DEFAULT_BUDGET_S = 270.0  # a 5-minute device call keeps half a minute for start and copies
TOLERANCE = 1e-4
FP16_TOLERANCE = 5e-3
CHECK_BLOCKS = (32, 1, 32, 4, 1)  # fits every variant on sm_90 and sm_87 (the AOT check)


class Run:
    """Results, the budget and the output file of one check."""

    def __init__(self, out: Path, budget_s: float, smoke: bool):
        self.out, self.budget_s, self.smoke = out, budget_s, smoke
        self.started = time.perf_counter()
        self.results: dict = {"environment": {}, "failures": [], "skipped": []}
        out.mkdir(parents=True, exist_ok=True)

    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def log(self, message: str) -> None:
        print(f"[{self.elapsed():6.1f} s] {message}", flush=True)

    def save(self) -> None:
        (self.out / "gpu_check.json").write_text(json.dumps(self.results, indent=1))

    def step(self, name: str, body: Callable[[], None], needs_s: float = 0.0) -> None:
        if self.elapsed() + needs_s > self.budget_s:
            self.log(f"skip {name}: {self.budget_s:.0f} s budget spent")
            self.results["skipped"].append(name)
            self.save()
            return
        try:
            body()
        except Exception as exc:  # OutOfResources, a compile error, an illegal address ...
            self.results["failures"].append(f"{name}: {type(exc).__name__}: {exc}")
            self.log(f"FAIL {name}: {type(exc).__name__}: {str(exc)[:300]}")
            traceback.print_exc()
        self.save()

    def record(self, section: str, row: dict, ok: bool | None = None) -> None:
        self.results.setdefault(section, []).append(row)
        if ok is False:
            self.results["failures"].append(f"{section}: {row.get('case', row)}")
        self.save()  # row by row: a run cut at its limit keeps what it measured


def check(run: Run, torch) -> int:
    """Every step within the budget (see the module docstring); 1 when a check failed."""
    import triton

    from ..kernels import triton_ops
    from ..kernels.torch_ops import describe_torch, describe_unfused
    from ..model import build_model
    from .kernel import make_inputs
    from .measure import median_ms, peak_bytes

    smoke = run.smoke
    device = torch.device("cpu" if smoke else "cuda")
    image = (64, 64) if smoke else (480, 640)
    torch.backends.cuda.matmul.allow_tf32 = False  # the reference in fp32
    torch.backends.cudnn.allow_tf32 = False
    run.results["environment"] = {
        "device": "cpu (interpreter)" if smoke else torch.cuda.get_device_name(device),
        "torch": torch.__version__, "triton": triton.__version__,
        "cuda": torch.version.cuda, "smoke": smoke,
        "budget_s": None if run.budget_s == float("inf") else run.budget_s}
    run.log(f"environment {run.results['environment']}")

    def compare(case: str, fused, reference, tolerance: float) -> None:
        worst = (fused - reference).abs().max().item() if fused.numel() else 0.0
        ok = bool(torch.isfinite(fused).all()) and worst <= tolerance
        run.record("correctness", {"case": case, "max_abs_diff": worst, "tolerance": tolerance,
                                   "ok": ok}, ok)
        run.log(f"{'ok  ' if ok else 'FAIL'} {case}: max |fused - torch| {worst:.2e}")

    def self_test() -> None:
        for variant in ("A48",) if smoke else ("A48", "U128"):
            model = build_model(variant).to(device).eval()
            with torch.no_grad():
                reason = triton_ops.self_test(
                    lambda backend, levels, kp, size, model=model: model.describe(
                        levels, kp, size, backend=backend),
                    model.config.channels, device, 1024)
            run.record("self_test", {"case": variant, "reason": reason}, reason is None)
            run.log(f"{'ok  ' if reason is None else 'FAIL'} self-test {variant}: "
                    f"{reason or 'fused == torch'}")

    def correctness() -> None:
        counts = (1, 33) if smoke else (1, 33, 1000)
        for variant in ("A48", "T64") if smoke else ("A48", "T64", "L64", "U128"):
            for count in counts:
                inputs, max_offset = make_inputs(variant, count, image, device, batch=2,
                                                 border=True)
                with torch.no_grad():
                    fused = triton_ops.describe_triton(*inputs, max_offset=max_offset,
                                                       blocks=CHECK_BLOCKS)
                    compare(f"{variant} B2 N{count}", fused,
                            describe_torch(*inputs, max_offset=max_offset), TOLERANCE)
        # The interpreter's cost is per program: few, large keypoint blocks there.
        variant, count, blocks = ("A48", 1024, (256, 4, 16, 4, 1)) if smoke else (
            "U128", 16384, CHECK_BLOCKS)
        inputs, max_offset = make_inputs(variant, count, image, device, batch=2)
        with torch.no_grad():
            compare(f"{variant} B2 N{count}", triton_ops.describe_triton(
                *inputs, max_offset=max_offset, blocks=blocks),
                describe_torch(*inputs, max_offset=max_offset), TOLERANCE)
        variant, batch, count = ("T64", 1, 40) if smoke else ("L64", 2, 150)
        inputs, max_offset = make_inputs(variant, count, image, device, batch=batch,
                                         border=True)
        reference = describe_torch(*inputs, max_offset=max_offset)
        for blocks in triton_ops.DESCRIPTOR_CONFIGS:
            with torch.no_grad():
                compare(f"{variant} B{batch} N{count} blocks {tuple(blocks)}",
                        triton_ops.describe_triton(*inputs, max_offset=max_offset,
                                                   blocks=blocks), reference, TOLERANCE)
        count = 33 if smoke else 70
        features, *rest = make_inputs("T64", count, image, device, batch=2, border=True)[0]
        nhwc = [f.contiguous(memory_format=torch.channels_last) for f in features]
        with torch.no_grad():
            compare("T64 channels-last maps", triton_ops.describe_triton(
                nhwc, *rest, blocks=CHECK_BLOCKS), describe_torch(features, *rest), TOLERANCE)
        for variant in ("T64",) if smoke else ("T64", "U128"):
            inputs, max_offset = make_inputs(variant, count, image, device, torch.float16,
                                             batch=2, border=True)
            features, *rest = inputs
            with torch.no_grad():
                compare(f"{variant} fp16 maps", triton_ops.describe_triton(
                    *inputs, max_offset=max_offset, blocks=CHECK_BLOCKS),
                    describe_torch([f.float() for f in features], *rest,
                                   max_offset=max_offset), FP16_TOLERANCE)

    def backward() -> None:
        (features, keypoints, size, weights), max_offset = make_inputs(
            "A48", 33 if smoke else 300, image, device, batch=2, border=True)
        leaves = [*features, keypoints, *weights]
        for leaf in leaves:
            leaf.requires_grad_(True)
        grad_out = torch.randn(2, keypoints.shape[1], 48, device=device)
        grads = []
        for describe, extra in ((triton_ops.describe_triton, {"blocks": CHECK_BLOCKS}),
                                (describe_torch, {})):
            out = describe(features, keypoints, size, weights, max_offset=max_offset, **extra)
            grads.append(torch.autograd.grad(out, leaves, grad_out))
        worst = max(((a - b).abs().max() / (b.abs().max() + 1e-6)).item()
                    for a, b in zip(*grads, strict=True))
        ok = worst <= 1e-4
        run.record("backward", {"case": "A48 B2", "worst_relative_diff": worst, "ok": ok}, ok)
        run.log(f"{'ok  ' if ok else 'FAIL'} backward A48: worst relative difference "
                f"{worst:.2e}")

    def autotune() -> None:
        for variant in ("U128", "A48"):
            inputs, max_offset = make_inputs(variant, 4096, image, device)
            started = time.perf_counter()
            with torch.no_grad():
                fused = triton_ops.describe_triton(*inputs, max_offset=max_offset)
            torch.cuda.synchronize(device)
            first_s = time.perf_counter() - started
            compare(f"{variant} N4096 autotuned", fused,
                    describe_torch(*inputs, max_offset=max_offset), TOLERANCE)
            for kernel, tuner in (("offsets", triton_ops._offsets_tuned),
                                  ("descriptor", triton_ops._descriptor_tuned)):
                timings = {str(config): _first(value) for config, value in
                           getattr(tuner, "configs_timings", {}).items()}
                row = {"case": f"{variant} {kernel}", "first_call_s": round(first_s, 2),
                       "chosen": str(tuner.best_config), "timings_ms": timings}
                run.record("autotune", row)
                run.log(f"{variant} {kernel}: first call {first_s:.1f} s, chosen "
                        f"{row['chosen']}, {len(timings)} timed: {timings}")

    def speed() -> None:
        impls = {"fused": triton_ops.describe_triton, "unfused": describe_unfused,
                 "chunked": describe_torch}
        for variant in ("A48", "U128"):
            for count in (32,) if smoke else (1024, 4096, 16384):
                inputs, max_offset = make_inputs(variant, count, image, device)
                for impl, describe in impls.items():
                    def call(describe=describe, inputs=inputs, max_offset=max_offset):
                        return describe(*inputs, max_offset=max_offset)
                    with torch.no_grad():  # tuned (or compiled) in the warm-up call
                        ms = median_ms(call, device, 1 if smoke else 20)
                        peak = peak_bytes(call, device) / 2**20
                    run.record("speed", {"variant": variant, "n": count, "impl": impl,
                                         "median_ms": ms, "keypoints_per_s": count / ms * 1e3,
                                         "peak_mib": peak})
                    run.log(f"{variant} N{count} {impl}: {ms:.3f} ms, peak {peak:.1f} MiB")
        run.results["bars"] = _bars(run.results["speed"])
        for line in run.results["bars"]:
            run.log(line)

    run.step("correctness", correctness)
    run.step("backward", backward)
    # Before the self-test, which tunes the same keys: a tuner keeps the timings of its last
    # tuning only, so each variant's are read right after its own.
    if smoke:
        run.results["skipped"].append("autotune (the interpreter has no autotuner)")
    else:
        run.step("autotune", autotune, needs_s=45)
    run.step("self_test", self_test)
    run.step("speed", speed, needs_s=20)
    failures = run.results["failures"]
    run.log(f"done: {len(failures)} failures {failures or ''}; skipped "
            f"{run.results['skipped'] or 'none'}")
    run.save()
    return 1 if failures else 0


def _first(value):
    return value[0] if isinstance(value, (list, tuple)) else value


def _bars(rows: list[dict]) -> list[str]:
    def get(variant, impl, n, key):
        return next((r[key] for r in rows
                     if r["variant"] == variant and r["impl"] == impl and r["n"] == n), None)
    lines = []
    fused, unfused = get("U128", "fused", 4096, "median_ms"), get("U128", "unfused", 4096,
                                                                   "median_ms")
    if fused and unfused:
        lines.append(f"bar U128 N=4096 fused speed-up over unfused: {unfused / fused:.2f}x "
                     f"(>= 2): {'PASS' if unfused / fused >= 2 else 'FAIL'}")
    large, small = get("A48", "fused", 16384, "keypoints_per_s"), get(
        "A48", "fused", 1024, "keypoints_per_s")
    if large and small:
        lines.append(f"bar A48 fused keypoints/s N=16384 / N=1024: {large / small:.2f} "
                     f"(>= 0.5): {'PASS' if large / small >= 0.5 else 'FAIL'}")
    return lines or ["bars: not measured at these sizes"]

