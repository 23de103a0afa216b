#!/usr/bin/env bash
# One-shot GPU check of the fused description kernel: install, test, measure.
#
#   benchmarks/gpu.sh [OUT_DIR]        (default OUT_DIR: bench_output/gpu)
#
# 1. installs a CUDA build of torch 2.13 + triton 3.9 and matplotlib/pytest into $VENV
#    (default .venv-gpu; set SKIP_INSTALL=1 to use the current python as is),
# 2. runs the kernel tests on the GPU (compiled Triton kernels, not the interpreter),
# 3. measures fused vs unfused vs chunked for every variant, N = 1024 ... 16384 (fp32), and
#    the fused kernel with fp16 maps, writing kernel.csv / kernel.png and the logs into OUT_DIR,
# 4. prints the two GPU bars of issue 4 (U128 fused >= 2x unfused at N=4096; A48 fused
#    throughput at 16384 >= 50% of that at 1024).
# Record the figures in docs/kernel.md with the GPU named (the CSV's device column).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-bench_output/gpu}
VENV=${VENV:-.venv-gpu}
TORCH_INDEX=${TORCH_INDEX:-https://download.pytorch.org/whl/cu128}
mkdir -p "$OUT"

if [[ "${SKIP_INSTALL:-0}" != 1 ]]; then
    test -x "$VENV/bin/python" || python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet --index-url "$TORCH_INDEX" torch==2.13.0
    "$VENV/bin/python" -m pip install --quiet triton==3.9.0 matplotlib==3.11.2 numpy \
        pytest pytest-timeout hypothesis
    "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e .
    PY="$VENV/bin/python"
else
    PY=${PYTHON:-python3}
fi

"$PY" - <<'EOF' | tee "$OUT/environment.txt"
import torch, triton
assert torch.cuda.is_available(), "no CUDA device visible"
print("gpu:", torch.cuda.get_device_name(0))
print("torch", torch.__version__, "cuda", torch.version.cuda, "triton", triton.__version__)
EOF

unset TRITON_INTERPRET
"$PY" -m pytest -q -p no:cacheprovider test/test_kernels_triton.py test/test_kernels.py \
    2>&1 | tee "$OUT/tests.log"

"$PY" -m clidd_ros.tools.bench_cli kernel --out "$OUT/fp32" --repeat 20 \
    2>&1 | tee "$OUT/bench_fp32.log"
"$PY" -m clidd_ros.tools.bench_cli kernel --out "$OUT/fp16" --repeat 20 --impl fused \
    --dtype float16 2>&1 | tee "$OUT/bench_fp16.log"

"$PY" - "$OUT/fp32/kernel.csv" <<'EOF' | tee "$OUT/bars.txt"
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
get = lambda v, impl, n, key: next(float(r[key]) for r in rows
                                   if r["variant"] == v and r["impl"] == impl and int(r["n"]) == n)
speedup = get("U128", "unfused", 4096, "latency_ms") / get("U128", "fused", 4096, "latency_ms")
flat = get("A48", "fused", 16384, "keypoints_per_s") / get("A48", "fused", 1024, "keypoints_per_s")
print(f"device: {rows[0]['device']}")
print(f"U128 N=4096 fused speed-up over unfused: {speedup:.2f}x (bar >= 2): "
      f"{'PASS' if speedup >= 2 else 'FAIL'}")
print(f"A48 fused throughput N=16384 / N=1024: {flat:.2f} (bar >= 0.5): "
      f"{'PASS' if flat >= 0.5 else 'FAIL'}")
EOF
echo "results in $OUT"
