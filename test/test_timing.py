"""Shared timing loops (clidd_ros.timing)."""
from __future__ import annotations

from clidd_ros.timing import time_in_turn


def test_time_in_turn_warms_up_then_alternates_the_order_and_times_each_call():
    order, now = [], [0.0]

    def call(name, cost):
        def run(index):
            order.append((name, index))
            now[0] += cost
        return run

    times = time_in_turn({"a": call("a", 0.001), "b": call("b", 0.003)}, 3,
                         clock=lambda: now[0])
    assert order == [("a", 0), ("b", 0),  # warm-ups
                     ("a", 0), ("b", 0), ("b", 1), ("a", 1), ("a", 2), ("b", 2)]
    assert {name: [round(t, 6) for t in ms] for name, ms in times.items()} == {
        "a": [1.0, 1.0, 1.0], "b": [3.0, 3.0, 3.0]}
