"""benchmarks/gpu.sh on a machine without a usable CUDA python: it stops with exit code 3 and
the reason before measuring, writes into the one output folder, and installs nothing. The GPU
check it runs (clidd_ros.tools.gpu_check) in its smoke mode: the same steps on the CPU under
TRITON_INTERPRET=1."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "gpu.sh"
NO_CUDA = 3  # the exit code gpu.sh documents for "no usable CUDA python"


@pytest.fixture
def machine(tmp_path):
    """PATH with `python3` = this interpreter (CPU torch) and `pip`/`pip3` that only log;
    every call to them goes to calls.log. Returns (environment, calls.log)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    calls = tmp_path / "calls.log"
    for name, target in (("python3", sys.executable), ("pip", None), ("pip3", None)):
        run = f'exec "{target}" "$@"' if target else "exit 1"
        (bin_dir / name).write_text(f'#!/bin/sh\necho "{name} $*" >> "{calls}"\n{run}\n')
        (bin_dir / name).chmod(0o755)
    env = {k: v for k, v in os.environ.items()
           if k not in ("OUT", "PYTHON", "INSTALL", "VENV", "PYTHONPATH")}
    env.update(PATH=f"{bin_dir}{os.pathsep}{env['PATH']}", CUDA_VISIBLE_DEVICES="",
               VENV=str(tmp_path / "venv"))
    return env, calls


def run_script(env: dict, *args: str) -> subprocess.CompletedProcess:
    # Started from elsewhere: the script finds the repository itself.
    return subprocess.run(["bash", str(SCRIPT), *args], env=env, cwd="/", capture_output=True,
                          text=True, timeout=300)


@pytest.mark.parametrize("how", ["OUT", "argument"])
def test_stops_without_cuda_before_measuring_and_installs_nothing(machine, tmp_path, how):
    env, calls = machine
    out = tmp_path / "results"
    if how == "OUT":
        env["OUT"] = str(out)
        done = run_script(env, str(tmp_path / "ignored_when_OUT_is_set"))
    else:
        done = run_script(env, str(out))
    output = done.stdout + done.stderr
    assert done.returncode == NO_CUDA, output
    assert "no CUDA device visible to" in output and "nothing measured" in output
    assert "torch.cuda.is_available() is False" in (out / "environment.txt").read_text()
    assert sorted(p.name for p in out.iterdir()) == ["environment.txt"]
    assert not (tmp_path / "ignored_when_OUT_is_set").exists()
    assert not Path(env["VENV"]).exists()
    logged = calls.read_text().splitlines()
    assert logged and all(line.startswith("python3 -") for line in logged), logged
    assert not any(word in line for line in logged for word in (" pip", " venv")), logged


def fake_cuda_torch(tmp_path: Path, version: str) -> str:
    """A `torch` (and `triton`) that report a CUDA device: the GPU machine's python as far as
    gpu.sh's environment check can tell."""
    root = tmp_path / f"fake_{version}"
    (root / "torch").mkdir(parents=True)
    (root / "torch" / "__init__.py").write_text(
        f"__version__ = {version!r}\n"
        "class version:\n    cuda = '12.8'\n"
        "class cuda:\n    is_available = staticmethod(lambda: True)\n"
        "    get_device_name = staticmethod(lambda index=0: 'fake GPU')\n")
    (root / "triton").mkdir()
    (root / "triton" / "__init__.py").write_text("__version__ = '3.6.0'\n")
    return str(root)


def test_refuses_torch_older_than_2_11(machine, tmp_path):
    env, _ = machine
    env["PYTHONPATH"] = fake_cuda_torch(tmp_path, "2.10.1+cu126")
    done = run_script(env, str(tmp_path / "results"))
    assert done.returncode == NO_CUDA, done.stdout + done.stderr
    assert "has torch 2.10.1+cu126; the kernels need torch >= 2.11" in done.stdout


def test_accepts_torch_2_11_and_reports_the_check_in_the_output_folder(machine, tmp_path):
    """Past the environment check the GPU check runs (and fails here, the torch being a
    stand-in), its log and status in the same folder."""
    env, calls = machine
    env.update(PYTHONPATH=fake_cuda_torch(tmp_path, "2.11.0+cu128"), GPU_CHECK_S="60")
    out = tmp_path / "results"
    done = run_script(env, str(out))
    assert done.returncode == 1, done.stdout + done.stderr
    assert "torch 2.11.0+cu128 cuda 12.8 triton 3.6.0" in (out / "environment.txt").read_text()
    summary = (out / "summary.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in summary] == ["gpu_check"]
    assert "(limit 60 s)" in summary[0]
    assert {"gpu_check.log", "summary.txt", "environment.txt"} <= {p.name for p in out.iterdir()}
    assert not any(" pip" in line for line in calls.read_text().splitlines())


def run_check(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "clidd_ros.tools.gpu_check", *args],
                          env={**os.environ, **(env or {})}, capture_output=True, text=True,
                          timeout=1200)


def test_check_without_cuda_stops_with_exit_3(tmp_path):
    done = run_check("--out", str(tmp_path), env={"CUDA_VISIBLE_DEVICES": ""})
    assert done.returncode == 3, done.stdout + done.stderr
    assert "no CUDA device" in done.stderr and not (tmp_path / "gpu_check.json").exists()


@pytest.mark.timeout(1200)
def test_smoke_mode_runs_every_step_on_the_cpu(tmp_path):
    """--smoke: self-test, correctness (explicit blocks, every descriptor configuration,
    channels-last, fp16, a 2 x 1024 batch), backward and the timing of the three
    implementations, through the interpreter; gpu_check.json holds every row."""
    done = run_check("--smoke", "--out", str(tmp_path))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    results = json.loads((tmp_path / "gpu_check.json").read_text())
    assert results["environment"]["device"] == "cpu (interpreter)"
    assert results["failures"] == []
    cases = [row["case"] for row in results["correctness"]]
    assert {"A48 B2 N1", "T64 B2 N33", "A48 B2 N1024", "T64 channels-last maps",
            "T64 fp16 maps"} <= set(cases)
    assert sum(case.startswith("T64 B1 N40 blocks") for case in cases) == 4
    assert all(row["ok"] for row in results["correctness"] + results["backward"])
    assert [row["reason"] for row in results["self_test"]] == [None]
    assert {(row["variant"], row["impl"]) for row in results["speed"]} == {
        (variant, impl) for variant in ("A48", "U128") for impl in ("fused", "unfused",
                                                                    "chunked")}
    assert results["skipped"] == ["autotune (the interpreter has no autotuner)"]
