"""A spawned worker's tie to its parent: it dies with it, even by SIGKILL (stdlib only).

This module imports nothing heavy on purpose: a spawned worker unpickles its pool's
initializer (``die_with_parent``) before anything else, so a parent killed while the worker
is still starting is noticed as soon as the interpreter is up, not after the estimator's
imports (seconds on a loaded machine).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1
"""Linux ``prctl`` option: the signal a process gets when its parent dies."""
WATCH_PARENT_S = 0.5
"""[s] How often a worker checks its parent where ``PR_SET_PDEATHSIG`` is not available."""


def die_with_parent(parent: int) -> None:
    """Make this worker process die as soon as its parent ``parent`` (the batch) dies, even
    by SIGKILL (the OOM killer): on Linux the kernel sends SIGKILL
    (``prctl(PR_SET_PDEATHSIG)``), elsewhere a daemon thread polls the parent's pid. A
    parent already gone before that (``os.getppid()`` is not ``parent``) ends the worker
    at once. The initializer of the local pool's workers."""
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:
        os._exit(1)
    if not armed:
        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(WATCH_PARENT_S)
            os._exit(1)

        threading.Thread(target=watch, name="watch-parent", daemon=True).start()
