"""GPU next to CPU: ``python benchmarks/gpu.py [--n 128] [--seeds 4096] [--agents 10] [--arches cpu,cuda] [--json]``.

The benchmark lives in ``taichi_porous.bench.gpu`` (its spawned processes must import it); this
script is its command line.
"""
import sys

from taichi_porous.bench.gpu import main

if __name__ == "__main__":
    sys.exit(main())
