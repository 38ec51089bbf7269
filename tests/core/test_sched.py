"""The latency path's short scheduler slice: applied to every thread, never to a child's default."""

from __future__ import annotations

import ctypes
import platform
import threading

import pytest

from portcas import sched

_SYS_SCHED_GETATTR = {"x86_64": 315, "aarch64": 275}


def _slice_ns(tid: int) -> int | None:
    nr = _SYS_SCHED_GETATTR.get(platform.machine())
    if nr is None:
        return None
    attr = sched._SchedAttr()
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(nr, tid, ctypes.byref(attr), ctypes.sizeof(attr), 0) != 0:
        return None
    return int(attr.sched_runtime)


def test_short_slice_reaches_every_thread_and_can_be_given_back() -> None:
    slicer = sched.ShortSlice(0.3)
    if not slicer.enabled or _slice_ns(threading.get_native_id()) is None:
        pytest.skip("no seccomp-free Linux with sched_getattr here")
    sched.set_thread_slice(0, 0.0)  # the default, whatever ran in this process before
    ready, done = threading.Event(), threading.Event()
    tids: list[int] = []

    def worker() -> None:
        tids.append(threading.get_native_id())
        ready.set()
        done.wait(5.0)

    t = threading.Thread(target=worker)
    t.start()
    ready.wait(5.0)
    try:
        before = _slice_ns(tids[0])
        if slicer.refresh() == 0 or _slice_ns(tids[0]) == before:
            pytest.skip("this kernel keeps no custom slice (older than 6.12)")
        assert _slice_ns(tids[0]) == 300_000
        assert _slice_ns(threading.get_native_id()) == 300_000
        assert slicer.refresh() == 0  # at most one scan a second
        # What a renderer spawned from a segmenter does: back to the default slice.
        assert sched.set_thread_slice(0, 0.0)
        assert _slice_ns(threading.get_native_id()) != 300_000
    finally:
        done.set()
        t.join()
        sched.set_thread_slice(0, 0.0)
