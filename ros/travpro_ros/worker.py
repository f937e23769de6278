"""The GPU side of the node: a one-frame slot filled by the ROS callbacks and one worker thread
that scores what it takes from it. No rclpy here: the node hands in a publish function.

The callbacks never wait for the GPU: `Slot.put` replaces a frame the worker has not taken yet
(that is what "dropped" counts; a QoS depth of 1 alone drops nothing once callbacks hand frames
off at once), so a slow GPU scores the newest frame, never a backlog.

Stream mode (`Engine.push`/`flush`, as examples/stream.rs): the frame just taken is submitted
before the previous one is read back. The Engine returns maps untagged, so the worker keeps the
frames in flight in order; it flushes as soon as no new frame waits, so a frame's maps never wait
for the next frame to arrive.
"""

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any

import travpro

from .frames import BAD_KINDS, BadFrame, compressed_array


@dataclass
class Frame:
    """One camera message on its way: its header, its pixels (or compressed bytes) and when the
    callback received it (time.monotonic())."""

    header: Any
    received: float
    array: Any = None
    order: str = "rgb"
    compressed: Any = None  # a CompressedImage, decoded on the worker (only frames scored)
    submitted: float = 0.0  # when its Engine.push (or infer) began
    returned: float = 0.0  # when the Engine returned its maps


class Slot:
    """One frame waiting for the worker; a newer frame replaces it."""

    def __init__(self):
        self._cv = threading.Condition()
        self._item = None
        self._closed = False

    def put(self, item):
        """Leaves `item` for the worker; True when it replaced a frame not yet taken."""
        with self._cv:
            replaced = self._item is not None
            self._item = item
            self._cv.notify()
            return replaced

    def take(self, timeout):
        """The waiting frame, or None after `timeout` seconds or once closed."""
        with self._cv:
            if self._item is None and not self._closed:
                self._cv.wait(timeout)
            item, self._item = self._item, None
            return item

    def waiting(self):
        with self._cv:
            return self._item is not None

    def close(self):
        with self._cv:
            self._closed = True
            self._cv.notify_all()


class Stats:
    """The counters /diagnostics reports, shared by the callbacks and the worker."""

    WINDOW = 200  # latencies kept for the percentiles

    def __init__(self):
        self._lock = threading.Lock()
        self.frames_in = 0
        self.scored = 0
        self.dropped = 0
        self.errors = 0
        self.bad = dict.fromkeys(BAD_KINDS, 0)
        self.latency = collections.deque(maxlen=self.WINDOW)  # receipt → publish, s
        self.engine = collections.deque(maxlen=self.WINDOW)  # Engine push (infer) → maps, s
        self.overhead = collections.deque(maxlen=self.WINDOW)  # the node's part of latency, s
        self.age = collections.deque(maxlen=self.WINDOW)  # header stamp → publish, s

    def count_in(self, replaced):
        with self._lock:
            self.frames_in += 1
            self.dropped += int(replaced)

    def count_bad(self, kind):
        """Counts a bad frame; True for the first of its kind (the one that is logged)."""
        with self._lock:
            self.bad[kind] += 1
            return self.bad[kind] == 1

    def count_error(self):
        with self._lock:
            self.errors += 1
            return self.errors

    def count_scored(self, latency, engine, age):
        with self._lock:
            self.scored += 1
            self.latency.append(latency)
            self.engine.append(engine)
            self.overhead.append(latency - engine)
            if age is not None:
                self.age.append(age)

    def snapshot(self):
        with self._lock:
            return {
                "frames_in": self.frames_in,
                "scored": self.scored,
                "dropped": self.dropped,
                "errors": self.errors,
                "bad": dict(self.bad),
                "latency": sorted(self.latency),
                "engine": sorted(self.engine),
                "overhead": sorted(self.overhead),
                "age": sorted(self.age),
            }


def percentile(sorted_values, p):
    """The p-th percentile (nearest rank) of sorted values, or None when there are none."""
    if not sorted_values:
        return None
    i = round(p / 100 * (len(sorted_values) - 1))
    return sorted_values[min(i, len(sorted_values) - 1)]


class Worker(threading.Thread):
    """Takes frames from the slot and scores them on one Engine for the node's life.

    publish(frame, pi, d) is called on this thread for each frame scored; bad(kind, message) for
    a frame that cannot be read; error(message) for a GPU error on one frame; lost(message) once
    when the GPU device is lost, crash(exception) for anything else unexpected (the thread then
    ends in both cases).
    """

    def __init__(self, engine, slot, stats, stream, publish, bad, error, lost, crash):
        super().__init__(name="travpro-gpu", daemon=True)
        self.engine, self.slot, self.stats, self.stream = engine, slot, stats, stream
        self._publish, self._bad, self._error, self._lost, self._crash = publish, bad, error, lost, crash
        self._halt = threading.Event()
        self._in_flight = collections.deque()  # frames pushed, not yet returned (stream)

    def stop(self):
        self._halt.set()
        self.slot.close()

    def run(self):
        while not self._halt.is_set():
            frame = self.slot.take(0.1)
            if frame is None:
                continue
            try:
                self._score(frame)
            except travpro.DeviceLostError as e:
                self._lost(str(e))
                return
            except ValueError as e:
                # refused before any GPU work (a frame over the Engine's size limit): nothing in
                # flight changed
                self._bad("size", str(e))
            except travpro.TravproError as e:
                # a GPU error on one frame: report it, drop what was in flight, go on
                self._error(str(e))
                try:
                    self._resync()
                except travpro.DeviceLostError as lost:
                    self._lost(str(lost))
                    return
            except Exception as e:
                self._crash(e)
                return

    def _score(self, frame):
        if frame.compressed is not None:
            try:
                frame.array, frame.order = compressed_array(frame.compressed)
            except BadFrame as e:
                self._bad(e.kind, str(e))
                return
            frame.compressed = None
        frame.submitted = time.monotonic()
        if not self.stream:
            maps = self.engine.infer(frame.array, frame.order)
            self._done(frame, maps)
            return
        maps = self.engine.push(frame.array, frame.order)
        self._in_flight.append(frame)
        if maps is not None:
            self._done(self._in_flight.popleft(), maps)
        if not self.slot.waiting():
            maps = self.engine.flush()
            if maps is not None:
                self._done(self._in_flight.popleft(), maps)

    def _resync(self):
        """After a failed GPU call the frames in flight can no longer be matched to the maps the
        Engine returns (a failed push may have lost either the new frame or the oldest one):
        the rest of the stream is drained and dropped, so no maps go out under another header."""
        self._in_flight.clear()
        for _ in range(3):  # at most 2 in flight
            try:
                if self.engine.flush() is None:
                    return
            except travpro.DeviceLostError:
                raise
            except travpro.TravproError:
                pass

    def _done(self, frame, maps):
        frame.returned = time.monotonic()
        self._publish(frame, *maps)
