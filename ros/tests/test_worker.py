"""The worker and its slot without ROS or a GPU: a stand-in Engine with the real one's streaming
contract (push returns the previous frame's maps, flush the last; maps carry no tag) whose maps
name the frame they came from, so a map published under another frame's header shows."""

import threading
import time

import numpy as np

import travpro
from travpro_ros.worker import Frame, Slot, Stats, Worker


class FakeEngine:
    """Maps of a frame = arrays filled with the frame's first pixel (its id); push/flush as the
    Engine's double buffer; `fail` makes the push of a given id raise."""

    def __init__(self, fail=None, delay=0.0, fail_finish=()):
        self.pending = []
        self.fail = fail or {}
        self.fail_finish = set(fail_finish)
        self.delay = delay
        self.pushed = []

    @property
    def in_flight(self):
        return len(self.pending)

    def _maps(self, fid):
        return np.full((2, 3), fid, np.float32), np.full((2, 3), -fid, np.float32)

    def push(self, frame, order="rgb"):
        fid = int(frame[0, 0, 0])
        time.sleep(self.delay)
        if fid in self.fail:
            raise self.fail[fid]
        self.pushed.append(fid)
        self.pending.append(fid)
        if fid in self.fail_finish and len(self.pending) == 2:
            # the new frame is submitted, reading back the older one fails: its maps are lost
            self.pending.pop(0)
            raise travpro.TravproError(f"readback failed under frame {fid}")
        if len(self.pending) < 2:
            return None
        return self._maps(self.pending.pop(0))

    def flush(self):
        return self._maps(self.pending.pop(0)) if self.pending else None

    def infer(self, frame, order="rgb"):
        return self._maps(int(frame[0, 0, 0]))


def frame(fid):
    a = np.zeros((2, 2, 3), np.uint8)
    a[0, 0, 0] = fid
    return Frame(header=fid, received=time.monotonic(), array=a, order="rgb")


def run_worker(engine, frames, stream=True, gap=0.0):
    slot, stats = Slot(), Stats()
    out, bad, errors, lost = [], [], [], []
    done = threading.Event()
    w = Worker(
        engine,
        slot,
        stats,
        stream,
        # as the node's publish: counts the frame scored
        publish=lambda f, pi, d: (out.append((f.header, int(pi[0, 0]), int(-d[0, 0]))), stats.count_scored(0, 0, None)),
        bad=lambda k, m: bad.append(k),
        error=errors.append,
        lost=lambda m: (lost.append(m), done.set()),
        crash=lambda e: (errors.append(repr(e)), done.set()),
    )
    w.start()
    for f in frames:
        stats.count_in(slot.put(f))
        time.sleep(gap)
    time.sleep(0.3)
    w.stop()
    w.join(5)
    return out, bad, errors, lost, stats.snapshot()


def test_every_map_is_published_under_its_own_frame():
    for stream in (True, False):
        out, _, errors, _, s = run_worker(FakeEngine(), [frame(i) for i in range(1, 30)], stream, gap=0.005)
        assert not errors
        assert out and all(h == a == b for h, a, b in out), out
        assert [h for h, _, _ in out] == sorted(h for h, _, _ in out)
        assert s["scored"] + s["dropped"] == s["frames_in"] == 29


def test_a_slow_engine_drops_old_frames_and_scores_the_newest():
    out, _, _, _, s = run_worker(FakeEngine(delay=0.05), [frame(i) for i in range(1, 41)], gap=0.002)
    assert s["dropped"] > 20 and s["scored"] + s["dropped"] == 40
    assert out[-1][0] == 40 and all(h == a for h, a, _ in out)


def test_a_failed_push_never_mislabels_maps():
    # frame 5's push fails (a GPU error): maps of every other frame stay under their own header
    eng = FakeEngine(fail={5: travpro.TravproError("injected")})
    out, _, errors, lost, _ = run_worker(eng, [frame(i) for i in range(1, 12)], gap=0.01)
    assert errors == ["injected"] and not lost
    assert all(h == a == b for h, a, b in out), out
    assert 11 in [h for h, _, _ in out]


def test_a_failed_readback_inside_push_never_mislabels_maps():
    # frames queue up (a slow engine), so pushes meet a frame in flight; the readback inside the
    # push of every 4th frame fails and loses the older frame's maps
    eng = FakeEngine(delay=0.02, fail_finish=range(4, 200, 4))
    out, _, errors, lost, _ = run_worker(eng, [frame(i) for i in range(1, 120)], gap=0.004)
    assert errors and not lost
    assert out and all(h == a == b for h, a, b in out), out


def test_value_error_is_a_bad_frame_and_device_loss_ends_the_worker():
    eng = FakeEngine(fail={3: ValueError("frame is 20000×2 pixels"), 6: travpro.DeviceLostError("GPU device lost: x")})
    out, bad, errors, lost, _ = run_worker(eng, [frame(i) for i in range(1, 10)], gap=0.02)
    assert bad == ["size"] and not errors
    assert lost == ["GPU device lost: x"]
    assert all(h == a for h, a, _ in out) and max(h for h, _, _ in out) < 6


def test_slot_keeps_only_the_newest():
    s = Slot()
    assert s.put(1) is False and s.put(2) is True and s.waiting()
    assert s.take(0) == 2 and s.take(0.01) is None and not s.waiting()
    s.close()
    assert s.take(10) is None  # closed: no wait
