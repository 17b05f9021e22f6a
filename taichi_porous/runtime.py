"""The one place that initialises Taichi.

``init(arch="auto")`` picks CUDA when a CUDA device is present, else the CPU. The arch may also
come from the environment variable ``TAICHI_POROUS_ARCH`` (auto|cpu|cuda|vulkan) and the float
precision from ``TAICHI_POROUS_PRECISION`` (f32|f64). The offline cache stays on, so a kernel is
compiled once per machine; ``compile_seconds`` of a timed call is its first-call overhead.

Taichi calls must come from the thread that ran ``init``; worker processes must be spawned, never
forked after ``init``.
"""
from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from dataclasses import dataclass

import taichi as ti

ARCHES = ("auto", "cpu", "cuda", "vulkan")
# Taichi 1.7 splits a CPU range-for into one contiguous block per thread of at least this many
# iterations (``make_cpu_multithreaded_range_for``): a loop over fewer items runs on one thread,
# so kernels that spread a few items over the threads give each item this many iterations
CPU_TASK_ITEMS = 512
PRECISIONS = ("f32", "f64")


@dataclass(frozen=True)
class RuntimeInfo:
    """What ``init`` chose. ``arch`` is Taichi's name of the backend (x64, arm64, cuda, vulkan)."""

    arch: str
    precision: str
    threads: int
    init_seconds: float

    @property
    def cpu(self) -> bool:
        return self.arch in ("x64", "arm64")


_info: RuntimeInfo | None = None
_thread: int | None = None


def _cuda_present() -> bool:
    try:
        return bool(ti.lang.misc.is_arch_supported(ti.cuda))
    except Exception:  # noqa: BLE001 - any probe failure means no usable CUDA
        return False


def _plain_debug_info() -> None:
    """Taichi 1.7 formats a wrapped source excerpt (``textwrap``) for every AST node of every
    kernel it builds, for error messages: half of the Python-side build that each process pays
    before the offline cache is even consulted (2.8 of 5.3 s for the Darcy solver's kernels).
    Keep the file, line and function of each node, without the excerpt."""
    try:
        from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext
    except ImportError:  # another Taichi layout: leave it as it is
        return
    if getattr(ASTTransformerContext.get_pos_info, "plain", False):
        return

    def get_pos_info(self, node):
        return f'File "{self.file}", line {node.lineno + self.lineno_offset}, in {self.func.func.__name__}:\n'

    get_pos_info.plain = True
    ASTTransformerContext.get_pos_info = get_pos_info


def init(arch: str | None = None, precision: str | None = None, threads: int | None = None) -> RuntimeInfo:
    """Initialise Taichi once; later calls return the first choice (and refuse a conflicting one)."""
    global _info, _thread
    arch = (arch or os.environ.get("TAICHI_POROUS_ARCH") or "auto").lower()
    precision = (precision or os.environ.get("TAICHI_POROUS_PRECISION") or "f32").lower()
    if arch not in ARCHES:
        raise ValueError(f"arch {arch!r}: expected one of {', '.join(ARCHES)}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if _info is not None:
        return _info
    if arch == "auto":
        target = ti.cuda if _cuda_present() else ti.cpu
    else:
        target = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}[arch]
    kwargs = dict(
        arch=target,
        default_fp=ti.f64 if precision == "f64" else ti.f32,
        default_ip=ti.i32,
        offline_cache=True,
        # Every UAV recomputes the others' families, so kernels must give the same bits on every
        # flight computer: fast math (Taichi's default) lets LLVM fuse multiply-adds and reorder
        # sums as the host CPU allows; strict FP does neither, at no cost measured here
        fast_math=False,
        random_seed=0,
        log_level=ti.WARN,
        kernel_profiler=os.environ.get("TAICHI_POROUS_PROFILE") == "1",
    )
    if "TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES" not in os.environ:
        # Every grid shape instantiates its own kernels; Taichi's 100 MB default evicts (LRU) a
        # project's kernels after a few scenarios and the next run recompiles them (~200 MiB, seconds).
        kwargs["offline_cache_max_size_of_files"] = 1 << 30
    if threads:
        kwargs["cpu_max_num_threads"] = int(threads)
    _plain_debug_info()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):  # ti.init prints its arch to stdout
        ti.init(**kwargs)
    chosen = str(ti.lang.impl.current_cfg().arch).split(".")[-1]
    if arch != "auto" and arch != "cpu" and chosen != arch:
        raise RuntimeError(f"arch {arch!r} requested but Taichi fell back to {chosen!r}")
    _info = RuntimeInfo(chosen, precision, int(threads or os.cpu_count() or 1), time.perf_counter() - t0)
    _thread = threading.get_ident()
    return _info


def finish() -> None:
    """Write the offline cache of the kernels compiled so far (Taichi does it at a normal exit; a
    worker process that is killed would lose it) and release Taichi. ``init`` may follow."""
    global _info, _thread
    if _info is not None:
        ti.reset()
        _info = _thread = None


def ensure() -> RuntimeInfo:
    """``init()`` with defaults unless already initialised; checks the calling thread."""
    if _info is None:
        return init()
    if threading.get_ident() != _thread:
        raise RuntimeError("Taichi must be called from the thread that initialised it")
    return _info


def real_dtype():
    """Taichi float type of the chosen precision."""
    return ti.f64 if ensure().precision == "f64" else ti.f32


def np_real():
    """numpy float type of the chosen precision."""
    import numpy as np

    return np.float64 if ensure().precision == "f64" else np.float32


def sync() -> None:
    """Wait for queued kernels (needed before timing on GPU); nothing to wait for before ``init``."""
    if _info is not None:
        ti.sync()


@contextlib.contextmanager
def without_cfg_optimization():
    """Kernels first called inside compile without Taichi's control-flow-graph optimisation
    (store-to-load forwarding and dead-store elimination across a kernel's control flow), which
    LLVM's own passes repeat. On the fused MGPCG kernels it took 15 of their 19 s of compilation
    (Taichi 1.7, 12-21) for no run-time gain measured; elsewhere (the count grid's, the speed
    profiles') turning it off cost run time, so it is off only where asked. The offline cache keys
    a kernel by this setting, so a kernel is always compiled, and cached, the same way."""
    cfg = ti.lang.impl.current_cfg()
    saved = cfg.cfg_optimization
    cfg.cfg_optimization = False
    try:
        yield
    finally:
        cfg.cfg_optimization = saved


class Timer:
    """Accumulates wall seconds per named phase, for summaries and ``profile``. A phase entered
    inside another is the inner one's time only (the outer's excludes it), so phases never count
    a second twice and add up to at most the wall time."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._inner: list[float] = []  # per open phase: seconds spent in phases inside it

    def phase(self, name: str):
        timer = self

        class _Phase:
            def __enter__(self_inner):
                timer._inner.append(0.0)
                self_inner.t0 = time.perf_counter()

            def __exit__(self_inner, *exc):
                sync()
                elapsed = time.perf_counter() - self_inner.t0
                inner = timer._inner.pop()
                timer.seconds[name] = timer.seconds.get(name, 0.0) + elapsed - inner
                if timer._inner:
                    timer._inner[-1] += elapsed

        return _Phase()
