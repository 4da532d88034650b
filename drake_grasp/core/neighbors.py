"""Fixed-radius neighbour candidates from a uniform cell grid (cell lists).

A k-d tree query costs O(log M) per query point plus its output; at a realistic, bounded
density of known grasps the log term dominates, and the cost keeps growing with the size of the
known set. Binning the known grasps into cubic cells of half the search radius and reading the
few cells around each query costs O(1) per query instead, independent of the number of known
grasps. Candidates are a superset of the ball (about twice its volume); callers apply the exact
distance test.
"""

from __future__ import annotations

import numpy as np

#: Cells per search radius: finer cells hug the ball better but mean more ranges per query.
_CELLS_PER_RADIUS = 2


class CellGrid:
    """Known points sorted by cell, with an O(1) cell -> index-range table.

    Parameters
    ----------
    points : ndarray (M, 3)
        Positions to index.
    radius : float
        Search radius the grid is tuned for (cells of ``radius / 2``).
    """

    def __init__(self, points: np.ndarray, radius: float):
        points = np.asarray(points, dtype=np.float64)
        self.radius = float(radius)
        self.cell = self.radius / _CELLS_PER_RADIUS
        M = len(points)
        cells = np.floor(points / self.cell).astype(np.int64)
        self.origin = cells.min(axis=0) if M else np.zeros(3, np.int64)
        cells -= self.origin
        self.shape = (cells.max(axis=0) + 1) if M else np.ones(3, np.int64)
        nx, ny, nz = (int(s) for s in self.shape)
        key = (cells[:, 0] * ny + cells[:, 1]) * nz + cells[:, 2]
        self.order = np.argsort(key, kind="stable")
        skey = key[self.order]
        n_cells = nx * ny * nz
        # A dense start table when the grid is not much larger than the data; otherwise a
        # binary search over the sorted keys (still exact, O(log M) per range).
        if n_cells <= max(8 * M, 1 << 20):
            self._start = np.searchsorted(skey, np.arange(n_cells + 1))
            self._skey = None
        else:
            self._start = None
            self._skey = skey

    def _lookup(self, keys: np.ndarray) -> np.ndarray:
        if self._start is not None:
            return self._start[keys]
        return np.searchsorted(self._skey, keys)

    def ranges(self, queries: np.ndarray):
        """Index ranges of the cells that can hold points within ``radius`` of each query.

        Parameters
        ----------
        queries : ndarray (N, 3)

        Returns
        -------
        qi : ndarray (R,)
            Query of each range (non-decreasing).
        lo : ndarray (R,)
            First position of the range in the grid's sorted order.
        lengths : ndarray (R,)
            Number of points in the range.
        """
        nx, ny, nz = (int(s) for s in self.shape)
        n = len(queries)
        u = queries / self.cell - self.origin  # continuous cell coordinates
        base = np.floor(u[:, :2]).astype(np.int64)
        span = np.arange(-_CELLS_PER_RADIUS, _CELLS_PER_RADIUS + 1)
        cx = base[:, 0, None, None] + span[None, :, None]  # (n, 5, 1)
        cy = base[:, 1, None, None] + span[None, None, :]  # (n, 1, 5)
        # Horizontal gap from the query to each column of cells, in cell units.
        gx = np.maximum(np.maximum(cx - u[:, 0, None, None], u[:, 0, None, None] - (cx + 1)), 0)
        gy = np.maximum(np.maximum(cy - u[:, 1, None, None], u[:, 1, None, None] - (cy + 1)), 0)
        r = float(_CELLS_PER_RADIUS)
        h2 = r * r - gx * gx - gy * gy  # (n, 5, 5): squared vertical reach within the ball
        cx, cy = np.broadcast_arrays(cx, cy)
        ok = (h2 >= 0) & (cx >= 0) & (cx < nx) & (cy >= 0) & (cy < ny)
        h = np.sqrt(np.maximum(h2, 0.0))
        uz = u[:, 2, None, None]
        z0 = np.floor(uz - h)
        z1 = np.floor(uz + h)
        ok &= (z1 >= 0) & (z0 <= nz - 1)
        z0 = np.clip(z0, 0, nz - 1).astype(np.int64)
        z1 = np.clip(z1, 0, nz - 1).astype(np.int64)
        col = (np.clip(cx, 0, nx - 1) * ny + np.clip(cy, 0, ny - 1)) * nz
        lo = self._lookup((col + z0)[ok])
        hi = self._lookup((col + z1)[ok] + 1)
        qi = np.broadcast_to(np.arange(n)[:, None, None], ok.shape)[ok]
        return qi, lo, hi - lo

    @staticmethod
    def expand(qi: np.ndarray, lo: np.ndarray, lengths: np.ndarray):
        """Expand ranges into candidate pairs (i, k): query index and sorted-order position."""
        total = int(lengths.sum())
        offs = np.cumsum(lengths) - lengths
        k = np.repeat(lo - offs, lengths) + np.arange(total)
        return np.repeat(qi, lengths), k

    def candidates(self, queries: np.ndarray):
        """Candidate (query, known) pairs: every pair within ``radius`` is included.

        Returns
        -------
        i : ndarray (T,)
            Query index of each candidate.
        k : ndarray (T,)
            Position of the candidate in the grid's sorted order (``order[k]`` is its index
            in the original points).
        """
        return self.expand(*self.ranges(queries))
