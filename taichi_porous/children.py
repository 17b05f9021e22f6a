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


def exit_with_parent() -> None:
    """In a process started by ``multiprocessing``: end it (``os._exit(1)``, no cleanup: the parent
    that would read its results is gone) once its parent has died. A daemon thread waits on the
    parent's sentinel (``multiprocessing.parent_process().join()``, which returns when the parent's
    end of the start-up pipe closes: at its death, whatever the start method), so the child ends
    as soon as that thread next holds the GIL; it makes no Taichi call. Does nothing in a process
    ``multiprocessing`` did not start."""
    parent = mp.parent_process()
    if parent is None:
        return

    def watch() -> None:
        parent.join()
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
