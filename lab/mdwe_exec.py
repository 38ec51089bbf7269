"""Exec a command with memory-deny-write-execute on, like systemd's ``MemoryDenyWriteExecute=yes``.

``python -S lab/mdwe_exec.py PROGRAM ARGS...`` sets ``PR_SET_MDWE`` (Linux 6.3+; kept across
``execve``) and execs ``PROGRAM``: mappings that are both writable and executable are refused.
The namespace lab runs every unit that asks for it this way, so the services are tested under
the protection their units give them. Standard library only (runs with ``-S``).
"""

from __future__ import annotations

import ctypes
import os
import sys

PR_SET_MDWE = 65
PR_MDWE_REFUSE_EXEC_GAIN = 1


def main() -> None:
    if len(sys.argv) < 2:
        raise SystemExit("usage: mdwe_exec.py PROGRAM [ARGS...]")
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) != 0:
        # Older kernels (< 6.3) lack the switch; systemd would then also run the unit without
        # it, so run the program unprotected rather than fail the lab.
        err = ctypes.get_errno()
        print(
            f"mdwe_exec: prctl(PR_SET_MDWE) failed: {os.strerror(err)} (needs Linux 6.3+); "
            "running without memory-deny-write-execute",
            file=sys.stderr,
        )
    os.execv(sys.argv[1], sys.argv[1:])


if __name__ == "__main__":
    main()
