"""Which cells of a heightfield mesh the Sun's disk certainly lights, or certainly does not (numpy only).

A frame's shadow rays cost a third of it (one per sample, 16.8 M at 1024 x 1024 and 16 spp), yet on a
terrain nearly every sample lies in ground that the whole solar disk lights, or that none of it does.
One shadow ray per mesh vertex towards the disk's lowest point, and one towards its highest where the
first is blocked, decide a cell when every vertex around it agrees; the integrator then traces a
sample's own shadow ray only in the cells left undecided, along the shadows' edges.

Counted sample by sample on the default terrain (1024 x 1024 frames at 2000 m, 16 spp, sun 15-45 deg):
0-5 % of the samples fall in undecided cells, and 0-26 of the 16.8 M samples get another visibility
than their own shadow ray gives (507 at 5 deg, where a fifth of the ground is in shadow): shadows too
thin to reach any of the 16 vertices around a cell. `benchmarks/bench_render.py` prints how many
pixels of its frame differ from the frame with every shadow ray traced.
"""

from __future__ import annotations

import numpy as np

UNDECIDED, LIT, DARK = 0, 1, 2


def heightfield_grid(vertices_w, shape) -> tuple[float, float, float, float]:
    """Origin and signed steps of a mesh whose vertices are a row-major heightfield grid.

    Parameters
    ----------
    vertices_w : (H * W, 3) array
        Vertex ``i * W + j`` at ``x = x0 + j * dx``, ``y = y0 + i * dy`` (as `craternav.terrain` writes them).
    shape : (int, int)
        ``(H, W)``, both >= 2.

    Returns
    -------
    (x0, dx, y0, dy) : floats
        World x of column 0, step per column, world y of row 0 and step per row (m; steps non-zero).

    Raises
    ------
    ValueError
        The vertices are not such a grid.
    """
    if (len(shape) != 2 or not all(isinstance(n, (int, np.integer)) and n >= 2 for n in shape)):
        raise ValueError(f"heightfield_shape: expected (rows, columns), both integers >= 2, got {shape!r}")
    h, w = (int(n) for n in shape)
    v = np.asarray(vertices_w, dtype=float)
    if v.shape != (h * w, 3):
        raise ValueError(f"heightfield_shape: expected {h} x {w} = {h * w} vertices, got {len(v)}")
    x, y = v[:, 0].reshape(h, w), v[:, 1].reshape(h, w)
    x0, dx, y0, dy = x[0, 0], x[0, 1] - x[0, 0], y[0, 0], y[1, 0] - y[0, 0]
    tol = 1e-4 * max(abs(dx), abs(dy), 1e-9)
    regular = (abs(dx) > 0 and abs(dy) > 0
               and np.allclose(x, x0 + dx * np.arange(w)[None, :], rtol=0, atol=tol * max(w, h))
               and np.allclose(y, y0 + dy * np.arange(h)[:, None], rtol=0, atol=tol * max(w, h)))
    if not regular:
        raise ValueError(f"heightfield_shape: the vertices are not a row-major {h} x {w} grid (x stepping along "
                         "each row, y from row to row, at uniform steps)")
    return float(x0), float(dx), float(y0), float(dy)


def cell_states(lit_lo, blocked_hi) -> np.ndarray:
    """State of each cell of a heightfield from the shadow rays of its vertices.

    A cell is `LIT` when all 16 vertices of the 4 x 4 block around it (the cell's own 4 and the ring
    of 12 beyond) see the disk's lowest point, `DARK` when all 16 are blocked towards its highest
    point, else `UNDECIDED`. The ring keeps a band of at least one cell of traced rays between a
    vertex that saw the other state and the cells decided without them.

    Parameters
    ----------
    lit_lo, blocked_hi : (H, W) bool arrays
        Per vertex: the ray towards the lowest point of the disk is unblocked; the ray towards the
        highest point is blocked.

    Returns
    -------
    (H - 1, W - 1) uint8 array
        Cell ``[i, j]`` spans vertices ``[i:i + 2, j:j + 2]``.
    """
    lit_lo, blocked_hi = np.asarray(lit_lo, bool), np.asarray(blocked_hi, bool)
    if lit_lo.shape != blocked_hi.shape or lit_lo.ndim != 2 or min(lit_lo.shape) < 2:
        raise ValueError(f"lit_lo, blocked_hi: expected two (H, W) arrays of one shape with H, W >= 2, got "
                         f"{lit_lo.shape} and {blocked_hi.shape}")
    states = np.full((lit_lo.shape[0] - 1, lit_lo.shape[1] - 1), UNDECIDED, np.uint8)
    states[_all_around(blocked_hi)] = DARK
    states[_all_around(lit_lo)] = LIT
    return states


def _all_around(flags: np.ndarray) -> np.ndarray:
    """Per cell: every vertex of the 4 x 4 block around it is set (the grid's edge vertices repeated beyond it)."""
    a = np.pad(flags, 1, mode="edge")
    rows = a[:-3] & a[1:-2] & a[2:-1] & a[3:]
    return rows[:, :-3] & rows[:, 1:-2] & rows[:, 2:-1] & rows[:, 3:]
