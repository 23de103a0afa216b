"""The benchmarks behind `clidd-bench`, one module per benchmark, and what they share.

Each benchmark module exposes ``add_arguments(parser)`` and ``run(args) -> int`` (the exit
code; bad arguments or missing data raise ValueError, FileNotFoundError or RuntimeError with
a one-line message, which `clidd-bench` prints). What they share (timing, parsing, tables,
CSV, plots, the machine lines of every report) is :mod:`.measure`. ``gpu_check`` is the
time-boxed GPU check of the fused kernels (``python -m clidd_ros.tools.gpu_check``).
"""
