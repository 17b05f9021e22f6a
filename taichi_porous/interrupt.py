"""Ctrl-C that cannot be lost.

Taichi's kernel compiler runs Python code inside bare ``except: pass`` blocks (for instance
``taichi.lang.util.is_taichi_class``, called for every expression it transforms): a
KeyboardInterrupt raised there is swallowed, so a SIGINT during compilation (a cold offline cache,
as on a fresh clone) can be lost and the run go on to finish and write its output (the likely
cause of a fresh-clone test that once saw exit 0 instead of 130). The CLI's handler records the
signal as well as raising, and ``check()``, called at every progress step and before an output
replaces its file, raises again.
"""
from __future__ import annotations

import signal
import threading

_pending = False


def _handler(signum, frame):
    global _pending
    _pending = True
    raise KeyboardInterrupt


def install() -> None:
    """Record SIGINT as well as raising KeyboardInterrupt (main thread, default handler only)."""
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _handler)


def check() -> None:
    """Raise KeyboardInterrupt if a SIGINT came since ``install`` (even one something swallowed)."""
    if _pending:
        raise KeyboardInterrupt


def reset() -> None:
    """Forget a recorded SIGINT (tests)."""
    global _pending
    _pending = False
