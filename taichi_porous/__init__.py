"""taichi-porous: multi-UAV trajectory planning by Darcy flow through a porous medium."""
__version__ = "0.1.0"
