"""taichi-porous: multi-UAV trajectory planning by Darcy flow through a porous medium.

Kernels (Taichi) live in ``kernels``; planners (numpy, no Taichi) in ``planning``; the one
``ti.init`` in ``runtime``. Most users want the CLI (``taichi-porous --help``) or:

    from taichi_porous import runtime, scenario, verify
    from taichi_porous.planning import decentralized
"""
import os as _os

# Taichi prints a banner on import; keep stdout for our own output (JSON benchmarks, tables).
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

__version__ = "0.1.0"
__all__ = ["__version__"]
