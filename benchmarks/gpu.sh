#!/usr/bin/env bash
# One-shot GPU check of the fused description kernel: test and measure, within 10 minutes.
#
#   benchmarks/gpu.sh [OUT_DIR]
#
# Everything it writes goes into one folder: $OUT when set (what a device runner collects),
# else OUT_DIR, else bench_output/gpu.
#
# Python: $PYTHON, else python3, used as it is when it imports a CUDA torch >= 2.11 and
# triton (probe: import torch; assert torch.cuda.is_available()). The GPU machines this
# project borrows have those (torch 2.11, triton 3.6) and reach no package index, so nothing
# is installed unless INSTALL=1: then a CUDA torch + triton go into $VENV (default .venv-gpu)
# from $TORCH_INDEX first, for a machine with a GPU but no CUDA torch that reaches the index.
#
# Exit status: 0 every step ran (the bars' PASS / FAIL are in bars.txt); 3 no usable CUDA
# python: nothing measured and nothing installed, the reason on stderr and in
# environment.txt; 1 a step failed or ran out of its time (summary.txt says which).
#
# Steps, each cut at its limit in seconds (9 minutes in all, so that a 10-minute device call
# ends with the files written):
#   tests  TESTS_S=240  test/test_kernels_triton.py and test/test_kernels.py, compiled kernels
#   fp32   FP32_S=210   clidd-bench kernel fused / unfused / chunked, N = 1024 ... 16384, for
#                       FP32_VARIANTS (default A48 U128 M64: the bars' variants first; the CSV
#                       is written row by row, so a cut run keeps what it measured)
#   fp16   FP16_S=90    fused with fp16 maps, A48 and U128
# then bars.txt: the two GPU bars of issue 4 (U128 fused >= 2x unfused at N = 4096; A48 fused
# throughput at N = 16384 >= 50 % of that at N = 1024). Record the figures in docs/kernel.md
# with the GPU named (environment.txt, the CSV's device column).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT_DIR=${OUT:-${1:-bench_output/gpu}}
PY=${PYTHON:-python3}
VENV=${VENV:-.venv-gpu}
TORCH_INDEX=${TORCH_INDEX:-https://download.pytorch.org/whl/cu128}
mkdir -p "$OUT_DIR"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # the checkout, installed or not

# Exit 3 with the reason unless "$PY" has a CUDA device, torch >= 2.11 and triton.
check_environment() {
    "$PY" - <<'EOF' 2>&1 | tee "$OUT_DIR/environment.txt"
import importlib.util
import sys

try:
    import torch
except ImportError as exc:
    sys.exit(f"gpu.sh: no CUDA device usable: {sys.executable} cannot import torch ({exc})")
version = tuple(int(part) for part in torch.__version__.split("+")[0].split(".")[:2])
if not torch.cuda.is_available():
    sys.exit(f"gpu.sh: no CUDA device visible to {sys.executable} (torch {torch.__version__}, "
             "torch.cuda.is_available() is False); nothing measured")
if version < (2, 11):
    sys.exit(f"gpu.sh: {sys.executable} has torch {torch.__version__}; the kernels need "
             "torch >= 2.11")
try:
    import triton
except ImportError as exc:
    sys.exit(f"gpu.sh: {sys.executable} cannot import triton ({exc})")
print("python:", sys.executable)
print("gpu:", torch.cuda.get_device_name(0))
print("torch", torch.__version__, "cuda", torch.version.cuda, "triton", triton.__version__)
missing = [m for m in ("pytest", "numpy", "matplotlib") if importlib.util.find_spec(m) is None]
print("missing modules (steps that need them fail):", " ".join(missing) or "none")
EOF
}

if ! check_environment; then
    if [[ "${INSTALL:-0}" != 1 ]]; then
        echo "gpu.sh: stopped before measuring; see $OUT_DIR/environment.txt (INSTALL=1" \
             "installs a CUDA torch into $VENV first, where an index is reachable)" >&2
        exit 3
    fi
    test -x "$VENV/bin/python" || python3 -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet --index-url "$TORCH_INDEX" torch==2.13.0
    "$VENV/bin/python" -m pip install --quiet triton==3.9.0 matplotlib==3.11.2 numpy pytest
    PY="$VENV/bin/python"
    check_environment || exit 3
fi

failed=0
# run_step NAME LIMIT_S COMMAND...: output to NAME.log (and here), status to summary.txt.
run_step() {
    local name=$1 limit=$2 started=$SECONDS status=0 note=""
    shift 2
    timeout -k 10 "$limit" "$@" 2>&1 | tee "$OUT_DIR/$name.log" || status=$?
    if [[ $status == 124 || $status == 137 ]]; then note=", cut at the limit"; fi
    echo "$name: exit $status after $((SECONDS - started)) s (limit $limit s$note)" \
        | tee -a "$OUT_DIR/summary.txt"
    if [[ $status != 0 ]]; then failed=1; fi
}

: > "$OUT_DIR/summary.txt"
unset TRITON_INTERPRET
# addopts cleared: the project's --timeout needs pytest-timeout, which the machine may lack.
run_step tests "${TESTS_S:-240}" "$PY" -m pytest -o addopts= -q -ra -p no:cacheprovider \
    --durations=10 test/test_kernels_triton.py test/test_kernels.py
# shellcheck disable=SC2086  # FP32_VARIANTS is a list of names
run_step bench_fp32 "${FP32_S:-210}" "$PY" -m clidd_ros.tools.bench_cli kernel \
    --out "$OUT_DIR/fp32" --repeat 10 --variants ${FP32_VARIANTS:-A48 U128 M64}
run_step bench_fp16 "${FP16_S:-90}" "$PY" -m clidd_ros.tools.bench_cli kernel \
    --out "$OUT_DIR/fp16" --repeat 10 --impl fused --dtype float16 --variants A48 U128

"$PY" - "$OUT_DIR/fp32/kernel.csv" <<'EOF' | tee "$OUT_DIR/bars.txt"
import csv
import os
import sys

rows = list(csv.DictReader(open(sys.argv[1]))) if os.path.exists(sys.argv[1]) else []


def get(variant, impl, n, key):
    return next((float(r[key]) for r in rows
                 if r["variant"] == variant and r["impl"] == impl and int(r["n"]) == n), None)


print(f"device: {rows[0]['device'] if rows else 'no rows measured'}")
fused, unfused = get("U128", "fused", 4096, "latency_ms"), get("U128", "unfused", 4096,
                                                               "latency_ms")
if fused and unfused:
    speedup = unfused / fused
    print(f"U128 N=4096 fused speed-up over unfused: {speedup:.2f}x (bar >= 2): "
          f"{'PASS' if speedup >= 2 else 'FAIL'}")
else:
    print("U128 N=4096: not measured")
large, small = get("A48", "fused", 16384, "keypoints_per_s"), get("A48", "fused", 1024,
                                                                  "keypoints_per_s")
if large and small:
    print(f"A48 fused throughput N=16384 / N=1024: {large / small:.2f} (bar >= 0.5): "
          f"{'PASS' if large / small >= 0.5 else 'FAIL'}")
else:
    print("A48 fused N=1024 / 16384: not measured")
EOF
echo "results in $OUT_DIR"
exit "$failed"
