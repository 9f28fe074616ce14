"""Children that stop when their parent dies (Linux), for `fidex demo`'s services."""

from __future__ import annotations

import ctypes
import os
import signal
import sys

# Set by a parent (fidex demo) to its pid: this process gets SIGTERM, and stops as on Ctrl-C, when the
# parent dies, even by SIGKILL, instead of running on as an orphan.
EXIT_WITH_PARENT = "FIDEX_EXIT_WITH_PARENT"
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def exit_with_parent() -> None:
    """When EXIT_WITH_PARENT names this process's parent, have the kernel send SIGTERM when it dies."""
    parent = os.environ.pop(EXIT_WITH_PARENT, None)
    if parent is None or not sys.platform.startswith("linux"):
        return
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if str(os.getppid()) != parent:  # it died before the request was in place
        os.kill(os.getpid(), signal.SIGTERM)
