"""Spawned children that do not outlive their parent.

Benchmarks and profiles run each case in a fresh spawned process (Taichi is initialised once per
process and never forked). When the parent is killed (a signal, a closed terminal, a CI timeout)
such a child would otherwise go on planning for as long as its case takes, holding the CPUs.
``exit_with_parent`` makes it end itself once its parent is gone; the engine workers it started
then see their pipes close and end too.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time

POLL_SECONDS = 0.5


def exit_with_parent(poll_seconds: float = POLL_SECONDS) -> None:
    """In a process started by ``multiprocessing``: end it (``os._exit(1)``, no cleanup: the parent
    that would read its results is gone) within ``poll_seconds`` of its parent's death. A daemon
    thread watches ``os.getppid()``, which changes when an orphan is re-parented; it makes no
    Taichi call. Does nothing in a process ``multiprocessing`` did not start."""
    parent = mp.parent_process()
    if parent is None:
        return
    pid = parent.pid

    def watch() -> None:
        while os.getppid() == pid:
            time.sleep(poll_seconds)
        os._exit(1)

    if os.getppid() != pid:  # the parent died before we got here
        os._exit(1)
    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
