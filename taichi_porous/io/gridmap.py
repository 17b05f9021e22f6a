"""MovingAI grid maps (``.map``, octile) -> blocked cells and boxes.

Format: a header ``type octile``, ``height H``, ``width W``, ``map``, then H rows of W characters.
'@', 'O', 'T' (tree) and 'W' (water) are blocked; '.', 'G' and 'S' (swamp) are free. File row 0
is the max-y edge of the map; column 0 starts at the map origin x.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

BLOCKED = "@OTW"
FREE = ".GS"


def load_blocked(path, *, key: str = "path") -> np.ndarray:
    """(W, H) bool, indexed [x column, y row counted from the bottom]; True = blocked.

    Raises InputError(path, key, ...) for a missing or unreadable file, a bad header, a map whose
    size disagrees with its header, or an unknown terrain character.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("ascii")
    except FileNotFoundError:
        raise InputError(path, key, str(path), "an existing .map file") from None
    except UnicodeDecodeError:
        raise InputError(path, key, str(path), "an ASCII MovingAI .map file") from None
    except OSError as e:
        raise InputError(path, key, str(path), f"a readable .map file ({e.__class__.__name__})") from None
    lines = text.splitlines()
    header = {}
    body = None
    for n, line in enumerate(lines):
        words = line.split()
        if not words:
            continue
        if words[0].lower() == "map" and len(words) == 1:
            body = n + 1
            break
        if len(words) != 2:
            raise InputError(path, key, line.strip(), "header lines 'type octile', 'height H', 'width W', 'map'")
        header[words[0].lower()] = words[1]
    if body is None:
        raise InputError(path, key, str(path), "a MovingAI .map file (no 'map' line)")
    if header.get("type", "").lower() != "octile":
        raise InputError(path, key, header.get("type", "<missing>"), "'type octile'")
    try:
        h, w = int(header["height"]), int(header["width"])
    except (KeyError, ValueError):
        raise InputError(path, key, {k: header.get(k) for k in ("height", "width")},
                         "integer 'height' and 'width' header lines") from None
    if h < 1 or w < 1:
        raise InputError(path, key, (w, h), "width and height >= 1")
    rows = [line.rstrip("\r\n") for line in lines[body:]]
    while rows and not rows[-1].strip():
        rows.pop()
    if len(rows) != h:
        raise InputError(path, key, f"{len(rows)} rows", f"{h} rows (the header's height)")
    bad = [n for n, row in enumerate(rows) if len(row) != w]
    if bad:
        raise InputError(path, key, f"row {bad[0]} has {len(rows[bad[0]])} characters",
                         f"{w} characters per row (the header's width)")
    grid = np.frombuffer("".join(rows).encode("ascii"), dtype=np.uint8).reshape(h, w)
    blocked = np.isin(grid, np.frombuffer(BLOCKED.encode(), np.uint8))
    free = np.isin(grid, np.frombuffer(FREE.encode(), np.uint8))
    unknown = ~(blocked | free)
    if unknown.any():
        r, c = np.argwhere(unknown)[0]
        raise InputError(path, key, f"{chr(grid[r, c])!r} at row {r}, column {c}",
                         f"terrain characters {BLOCKED} (blocked) or {FREE} (free)")
    return np.ascontiguousarray(blocked[::-1].T)  # row 0 is max y; [x, y]


def blocked_boxes(blocked, cell_size: float, origin_xy=(0.0, 0.0), z_lo: float = 0.0,
                  z_hi: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Blocked cells of a (W, H) map as boxes: (mins (B, 3), maxs (B, 3)) in m.

    Cell [x, y] spans origin + [x, x + 1] * cell_size by origin + [y, y + 1] * cell_size, extruded
    over [z_lo, z_hi]. Consecutive blocked cells of a row (along x) are merged into one box.
    """
    b = np.asarray(blocked, dtype=bool)
    if b.ndim != 2:
        raise ValueError(f"blocked: shape {b.shape}, expected (W, H)")
    if not cell_size > 0:
        raise ValueError(f"cell_size {cell_size}: expected > 0")
    pad = np.zeros((b.shape[0] + 2, b.shape[1]), np.int8)
    pad[1:-1] = b
    step = np.diff(pad, axis=0)  # +1 where a run starts (at x), -1 just past its end
    xs, ys = np.nonzero(step.T == 1)[::-1]
    xe, _ = np.nonzero(step.T == -1)[::-1]
    # nonzero on the transpose walks row by row (y), then x: starts and ends pair up in order
    ox, oy = float(origin_xy[0]), float(origin_xy[1])
    cs = float(cell_size)
    mins = np.column_stack([ox + xs * cs, oy + ys * cs, np.full(len(xs), float(z_lo))])
    maxs = np.column_stack([ox + xe * cs, oy + (ys + 1) * cs, np.full(len(xs), float(z_hi))])
    return mins, maxs
