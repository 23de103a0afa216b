"""The ``main`` of every node (:func:`run_node`): ``--help``, ``--ros-args``, signals, spin,
clean shutdown and a bounded exit."""
from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

from .body import StartupError
from .params import params_file_problem, params_files_not_applied

EXIT_GRACE_S = 5.0  # after the exit line: the most DDS may take to tear down


class _StopWhileStarting(BaseException):
    """SIGINT/SIGTERM came while the node was being made (a warm-up can take seconds); a
    BaseException, as KeyboardInterrupt, so that no ``except Exception`` on the way keeps it."""


class _Signals:
    """SIGINT and SIGTERM while a node runs.

    Installed before ``rclpy.init``, whose own handlers (which shut the context down and wake
    the executor) then chain to this one. It records the signal and raises nothing, so a
    signal cannot cut the clean-up short, except while the node is being made: there it
    raises :class:`_StopWhileStarting`, so that a warm-up in progress does not hold the exit.
    """

    def __init__(self):
        import signal

        self.received: str | None = None
        self.starting = False
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, self._handle)

    def _handle(self, number, frame) -> None:
        import signal

        self.received = signal.Signals(number).name
        if self.starting:
            self.starting = False
            raise _StopWhileStarting

def rcl_reason(exc: BaseException) -> str:
    """rcl's error text as one line: no source locations, a params file named as such."""
    import re

    text = re.sub(r", at \S+:\d+", "", str(exc)).replace("failed to initialize rcl: ", "")
    parsed = re.match(r"Couldn't parse params file: '--params-file (.+?)'\. Error: (.+)", text)
    if parsed:
        return (f"--params-file {parsed.group(1)}: not a valid parameters file "
                f"({parsed.group(2).strip()})")
    # rclpy's InvalidParameterValueException names the parameter last, after its reason
    refused = re.match(r"Invalid parameter value \((.*)\) for parameter\. Reason: (.*): (\S+)$",
                       text, re.S)
    if refused:
        value, reason, name = refused.groups()
        bounds = re.match(r"Parameter \S+ out of range\.? Min: (\S+), Max: (\S+),", reason)
        if bounds:
            return f"parameter {name}: {value} is out of its range {bounds[1]} … {bounds[2]}"
        return f"parameter {name}: {value} is refused ({reason})"
    return " ".join(text.split())


def run_node(args: Sequence[str] | None, prog: str, help_text: str,
             make_node: Callable[[Any], Any]) -> int:
    """The body of each node's ``main``: --help, rclpy.init(args), spin, clean shutdown.

    Once rclpy is up the process ends with ``os._exit``: after the exit line DDS gets
    EXIT_GRACE_S to tear down (Fast DDS has been seen spinning forever in
    destroy_participant), so a node always exits, with its status.
    """
    args = list(sys.argv if args is None else args)
    ros_start = args.index("--ros-args") if "--ros-args" in args else len(args)
    if any(a in ("-h", "--help") for a in args[:ros_start]):
        print(help_text)
        return 0
    from ..runtime import rmw_problem

    problem = params_file_problem(args) or rmw_problem()  # rcl would exit at `import rclpy`
    if problem:
        print(f"{prog}: cannot start: {problem}", file=sys.stderr)
        return 2
    import rclpy
    import rclpy.logging
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.impl.implementation_singleton import rclpy_implementation

    from ..runtime import fastdds_setting, shorten_gil_switch_interval, tune_allocator

    allocator = tune_allocator()  # before the network's first allocations
    gil = shorten_gil_switch_interval()
    signals = _Signals()
    # rcl logs its own line before it fails on bad arguments; the one line below says it all.
    # (A --log-level for rcl among the arguments replaces this level.)
    rclpy.logging.set_logger_level("rcl", rclpy.logging.LoggingSeverity.FATAL)
    try:
        rclpy.init(args=args)  # the default context: SIGINT/SIGTERM handlers shut it down
    except rclpy_implementation.RCLError as exc:  # bad ROS arguments or parameter files
        print(f"{prog}: cannot start: {rcl_reason(exc)}", file=sys.stderr)
        return 2
    if rclpy.logging.get_logger_level("rcl") == rclpy.logging.LoggingSeverity.FATAL:
        rclpy.logging.set_logger_level("rcl", rclpy.logging.LoggingSeverity.UNSET)
    context = rclpy.get_default_context()
    node = None
    code = 0
    try:
        try:
            signals.starting = True
            node = make_node(context)
            signals.starting = False
        except _StopWhileStarting:
            print(f"{prog}: stopped by {signals.received} while starting", file=sys.stderr)
            return _end_process(code, prog, context, None)
        except (StartupError, ValueError, ParameterException,
                rclpy_implementation.RCLError) as exc:
            signals.starting = False
            if signals.received:  # a warm-up cut short by the signal is no start-up error
                print(f"{prog}: stopped by {signals.received} while starting", file=sys.stderr)
            else:
                code = 2
                print(f"{prog}: cannot start: {rcl_reason(exc)}", file=sys.stderr)
            return _end_process(code, prog, context, None)
        for line in params_files_not_applied(args, node.get_fully_qualified_name()):
            node.get_logger().warning(line)
        node.get_logger().info(f"{allocator}; {gil}; {fastdds_setting()}")
        # One executor thread: the heavy work runs on NewestWorker threads, and rclpy's
        # MultiThreadedExecutor added 7 ms per frame here (p99 507 ms; README, Benchmarks,
        # `clidd-bench node`). A parameter change that loads weights holds the
        # executor for the load (made on the worker thread, between frames); images
        # meanwhile stay in DDS (keep last qos_depth) and the ones overwritten there are
        # counted in lost_in_transport.
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            if node.finished is None:
                executor.spin()
            else:  # managed: until the shutdown transition (its reply is sent first)
                executor.spin_until_future_complete(node.finished)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except rclpy_implementation.RCLError:
            if context.ok():
                raise
            # a signal shut the context down while the executor was making its wait set
        finally:
            executor.shutdown()
        node.close()
        # stderr, not the node's logger: a signal has already shut rclpy (and /rosout) down
        if node.health is None:  # a managed node never configured
            print(f"{prog}: stopped; never configured", file=sys.stderr)
        else:
            counts = node.counted()
            print(f"{prog}: stopped; counted " + ", ".join(
                f"{name} {value}" for name, value in counts.items()), file=sys.stderr)
        return _end_process(code, prog, context, node)
    except BaseException:  # a bug: its traceback, then the same bounded exit
        import traceback

        traceback.print_exc()
        return _end_process(1, prog, context, node)


def _end_process(code: int, prog: str, context, node) -> int:
    """Destroy ``node`` and ``context`` on a helper thread, wait for it at most EXIT_GRACE_S,
    then end the process with ``code`` (``os._exit``: interpreter shutdown would tear DDS down
    once more, without a bound)."""
    import os

    def teardown() -> None:
        import rclpy

        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        context.destroy()

    helper = threading.Thread(target=teardown, name="clidd-exit", daemon=True)
    helper.start()
    helper.join(EXIT_GRACE_S)
    if helper.is_alive():
        print(f"{prog}: DDS did not shut down within {EXIT_GRACE_S:g} s; exiting anyway",
              file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
