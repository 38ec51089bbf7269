"""Scheduling hint for the latency path: a short scheduler slice for a service's threads.

On Linux 6.12 and later (EEVDF custom slices), ``sched_attr.sched_runtime`` of an ordinary
(``SCHED_OTHER``) thread is the slice it asks for, 0.1-100 ms. A thread with a short slice gets an
earlier virtual deadline when it wakes, so it preempts CPU-bound work (the virtual phones'
renderers, the simulator, anyone's batch job) at once instead of waiting out that work's slice.
Its share of the CPU does not change (that is what the nice value sets), so nothing starves.

The services on the pose path (segmenter, filter, router) ask for ``LATENCY_SLICE_MS``; the
CPU-bound ones (renderers, simulator) keep the default. A frame's path wakes about ten threads
across four processes; on a host whose cores are busy each wake-up could otherwise wait a default
slice (1.4 ms on this two-core host).

``ShortSlice().refresh()`` applies it to every thread of this process that does not have it yet
(zenoh starts its threads with the session, and may start more later: call ``refresh`` now and
then; it rescans at most once a second). It does nothing on other systems, on older kernels
(they refuse the setting), or under a seccomp filter (a systemd unit's
``SystemCallFilter=~@resources`` would kill the process for ``sched_setattr``).
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import platform
import sys
import time

log = logging.getLogger("portcas.sched")

LATENCY_SLICE_MS = 0.3
RESCAN_S = 1.0
# sched_setattr(2) by architecture (no libc wrapper).
_SYS_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274, "arm64": 274, "riscv64": 274, "armv7l": 380}


class _SchedAttr(ctypes.Structure):
    _fields_ = (
        ("size", ctypes.c_uint32),
        ("sched_policy", ctypes.c_uint32),
        ("sched_flags", ctypes.c_uint64),
        ("sched_nice", ctypes.c_int32),
        ("sched_priority", ctypes.c_uint32),
        ("sched_runtime", ctypes.c_uint64),
        ("sched_deadline", ctypes.c_uint64),
        ("sched_period", ctypes.c_uint64),
    )


def seccomp_filtered() -> bool:
    """Whether this process runs under a seccomp syscall filter (``/proc/self/status``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            return any(line.split()[1:2] == ["2"] for line in f if line.startswith("Seccomp:"))
    except OSError:
        return True


def set_thread_slice(tid: int, slice_ms: float) -> bool:
    """Ask for a ``slice_ms`` slice (0: the default) for thread ``tid``, keeping its nice value
    and ordinary policy. False where the system does not take it."""
    nr = _SYS_SCHED_SETATTR.get(platform.machine())
    if not sys.platform.startswith("linux") or nr is None:
        return False
    try:
        nice = os.getpriority(os.PRIO_PROCESS, tid)
    except OSError:
        return False
    attr = _SchedAttr(
        size=ctypes.sizeof(_SchedAttr),
        sched_policy=0,  # SCHED_OTHER
        sched_nice=nice,
        sched_runtime=round(slice_ms * 1e6),
    )
    libc = ctypes.CDLL(None, use_errno=True)
    return int(libc.syscall(nr, tid, ctypes.byref(attr), 0)) == 0


class ShortSlice:
    """Keeps every thread of this process on a short slice (see the module docstring)."""

    def __init__(self, slice_ms: float = LATENCY_SLICE_MS) -> None:
        self.slice_ms = slice_ms
        self.enabled = sys.platform.startswith("linux") and not seccomp_filtered()
        self._done: set[int] = set()
        self._scanned = -math.inf

    def refresh(self) -> int:
        """Apply to threads not done yet (at most one scan per ``RESCAN_S``); how many now."""
        now = time.monotonic()
        if not self.enabled or now - self._scanned < RESCAN_S:
            return 0
        self._scanned = now
        try:
            tids = {int(t) for t in os.listdir("/proc/self/task")}
        except OSError:
            self.enabled = False
            return 0
        self._done &= tids
        n = 0
        for tid in sorted(tids - self._done):
            if set_thread_slice(tid, self.slice_ms):
                n += 1
            elif not self._done and n == 0:
                # Refused (not Linux, no permission, an unknown architecture): leave it.
                log.debug("no custom scheduler slice on this system; left as it is")
                self.enabled = False
                return 0
            self._done.add(tid)
        return n
