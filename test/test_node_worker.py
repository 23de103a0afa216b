"""NewestWorker: newest-only hand-off and ``call``, the node's one thread for torch work."""
from __future__ import annotations

import threading

import pytest

from clidd_ros.nodes.worker import NewestWorker
from clidd_ros.timing import wait_until


@pytest.fixture
def worker():
    processed, errors, drops = [], [], []
    gate, busy = threading.Event(), threading.Event()

    def process(item, received):
        busy.set()
        gate.wait(10)
        processed.append((item, threading.current_thread().name))

    w = NewestWorker(process, lambda: drops.append(1), errors.append, name="test-worker")
    w.processed, w.errors, w.drops, w.gate, w.busy = processed, errors, drops, gate, busy
    yield w
    gate.set()
    w.stop()


def test_call_runs_on_the_worker_thread_and_returns(worker):
    worker.gate.set()
    assert worker.call(lambda: threading.current_thread().name) == "test-worker"
    assert worker.call(lambda: 41 + 1) == 42


def test_call_raises_the_functions_exception_in_the_caller(worker):
    def fail():
        raise ValueError("no such weights")

    with pytest.raises(ValueError, match="no such weights"):
        worker.call(fail)
    worker.gate.set()
    assert worker.call(lambda: "still alive") == "still alive"


def test_call_waits_for_the_frame_in_progress_then_runs_before_the_next(worker):
    worker.put("frame 1")  # held in process() until the gate opens
    # taken from the slot before frame 2 arrives (else frame 2 replaces it: newest only)
    assert worker.busy.wait(10)
    caller = threading.Thread(target=lambda: worker.call(
        lambda: worker.processed.append(("job", threading.current_thread().name))))
    caller.start()
    worker.put("frame 2")  # waits in the slot
    assert wait_until(lambda: worker._jobs)  # the job is queued
    worker.gate.set()
    caller.join(10)
    assert wait_until(lambda: len(worker.processed) == 3)
    assert [item for item, _ in worker.processed] == ["frame 1", "job", "frame 2"]
    assert {name for _, name in worker.processed} == {"test-worker"}


def test_call_from_the_worker_thread_runs_inline(worker):
    worker.gate.set()
    assert worker.call(lambda: worker.call(lambda: "nested")) == "nested"


def test_call_after_stop_is_refused(worker):
    worker.gate.set()
    worker.stop()
    with pytest.raises(RuntimeError, match="test-worker is stopped"):
        worker.call(lambda: None)


def test_a_frame_waiting_at_stop_or_put_after_it_is_a_drop(worker):
    """received = processed + dropped (+ failed) must hold at exit: the frame still waiting
    in the slot when the node stops, and one handed over afterwards, are drops."""
    worker.put("frame 1")  # held in process() until the gate opens
    assert wait_until(lambda: worker._slot is None)  # taken: frame 1 is in progress
    worker.put("frame 2")  # waits in the slot
    worker.stop(timeout=0.1)  # frame 1 is still held: stop returns before it is done
    assert worker.drops == [1]
    worker.put("frame 3")
    assert worker.drops == [1, 1]
    worker.gate.set()
    worker.stop()
    assert [item for item, _ in worker.processed] == ["frame 1"]
