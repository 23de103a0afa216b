"""The input side of a camera-rig node body (:class:`RigInput`), shared by the extractor and
the matcher."""
from __future__ import annotations

import time

from .worker import Counters


class RigInput:
    """The input side of a camera-rig node body, shared by the extractor and the matcher:
    per-camera subscription callbacks (``_rig_callback(camera)``) file each message into the
    body's :class:`clidd_ros.rig.RigSync` and hand the sets that leave it to the worker; a
    timer calls ``_expire_sets``; ``_dropped_set`` is the worker's drop callback.

    The body provides ``health`` (the sets' counters: ``sets``, ``dropped``), ``_cameras``
    (camera -> Health with ``received``, ``lost_in_transport``, ``unsynced``), ``_gaps_of``
    (camera -> SequenceGaps), ``_sync``, ``_sync_lock`` and ``worker``.
    """

    def _rig_callback(self, camera: str):
        from ..pipeline import stamp_seconds

        def callback(msg, info) -> None:
            counters = self._cameras[camera].counters
            counters.add("received")
            lost = self._gaps_of[camera].lost(info, msg)
            if lost:
                counters.add("lost_in_transport", lost)
            with self._sync_lock:
                left = self._sync.add(camera, stamp_seconds(msg.header), msg, time.monotonic())
            self._put_sets(left)
        return callback

    def _expire_sets(self) -> None:
        with self._sync_lock:
            left = self._sync.expire(time.monotonic())
        self._put_sets(left)

    def _put_sets(self, frame_sets) -> None:
        for frame_set in frame_sets:
            self.health.counters.add("sets")
            if not frame_set.complete:
                for camera in frame_set.frames:
                    self._cameras[camera].counters.add("unsynced")
            self.worker.put(frame_set)

    def _dropped_set(self, frame_set) -> None:
        self.health.dropped()
        for camera in frame_set.frames:
            self._cameras[camera].dropped()

    def _drain_sets(self) -> None:
        """At stop: the sets still waiting for cameras will never be processed (drops)."""
        with self._sync_lock:
            waiting = self._sync.drain()
        for frame_set in waiting:
            self._dropped_set(frame_set)

    def _rig_counted(self, parts: dict[str, Counters]) -> dict[str, int]:
        """The exit line: the sets' counters, then ``<part>.<counter>`` of each part."""
        counts = self.health.counters.snapshot()
        for name, counters in parts.items():
            counts.update({f"{name}.{key}": value for key, value in counters.snapshot().items()})
        return counts
