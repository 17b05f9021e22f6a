"""children.exit_with_parent: a spawned child ends once its parent is killed; without it, the same
child outlives its parent (so the test can fail)."""
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process states from /proc")

PARENT = textwrap.dedent("""
    import multiprocessing as mp, sys, time

    def child(guard):
        if guard:
            from taichi_porous.children import exit_with_parent
            exit_with_parent()
        time.sleep(120)

    if __name__ == "__main__":
        p = mp.get_context("spawn").Process(target=child, args=(sys.argv[1] == "guard",))
        p.start()
        print(p.pid, flush=True)
        time.sleep(120)
""")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


def _orphan(tmp_path, mode: str) -> int:
    """Start a parent that spawns a child, kill the parent, return the child's pid."""
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    env = {**os.environ, "PYTHONPATH": str(REPO)}  # the child imports the package from this checkout
    parent = subprocess.Popen([sys.executable, str(script), mode], stdout=subprocess.PIPE, text=True, env=env)
    with parent.stdout:
        pid = int(parent.stdout.readline())
    time.sleep(1.0)  # the child imports and starts its watch
    assert _alive(pid)  # (a child that failed to import would pass the guarded test for nothing)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    return pid


def _gone_within(pid: int, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return False


def test_a_guarded_child_ends_when_its_parent_is_killed(tmp_path):
    pid = _orphan(tmp_path, "guard")
    try:
        assert _gone_within(pid, 10.0)
    finally:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_an_unguarded_child_outlives_its_parent(tmp_path):
    pid = _orphan(tmp_path, "none")
    try:
        assert not _gone_within(pid, 1.5)
    finally:
        os.kill(pid, signal.SIGKILL)
