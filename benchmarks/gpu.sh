#!/usr/bin/env bash
# One-shot GPU check of the fused description kernels, within 5 minutes.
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
# Exit status: 0 the check ran and every correctness check held (the bars' PASS / FAIL are
# in gpu_check.log and gpu_check.json); 3 no usable CUDA python: nothing measured and nothing
# installed, the reason on stderr and in environment.txt; 1 a check failed or the step ran
# out of its time (summary.txt says which).
#
# One step, python -m clidd_ros.tools.gpu_check (its docstring lists what it checks and
# measures), with a budget of BUDGET_S=270 s that it keeps by skipping what is left, cut at
# GPU_CHECK_S=300 s in any case, so that a 5-minute device call can be run twice in a
# 15-minute lease. Record the figures in docs/kernel.md with the GPU named.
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
run_step gpu_check "${GPU_CHECK_S:-300}" env PYTHONUNBUFFERED=1 "$PY" -m clidd_ros.tools.gpu_check \
    --out "$OUT_DIR" --budget-s "${BUDGET_S:-270}"
echo "results in $OUT_DIR"
exit "$failed"
