"""Running a command from a test: its output as text, its exit status for the test to judge."""

from __future__ import annotations

import subprocess
from typing import Any


def run_text(argv: list[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` to the end with stdout and stderr captured as text.

    A non-zero exit does not raise: the test asserts on ``returncode`` and shows ``stderr``.
    ``kwargs`` go to ``subprocess.run`` (``cwd``, ``env``, ``timeout``, ``input``).
    """
    return subprocess.run(argv, capture_output=True, text=True, check=False, **kwargs)
