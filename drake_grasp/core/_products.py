"""Matrix products of many rows by a short inner dimension, computed in pieces of rows.

The planner's hot loops multiply blocks of per-grasp rows (inner dimension 2-7) by a whole point
set or known set: ``(m, k) @ (k, n)`` with m of 24 to a few hundred. OpenBLAS (0.3.x, the wheels'
build, on the development VM's AMD EPYC) takes ~5-7 ns per output element for 24 rows or more and
~2 ns for up to 20 (another kernel path), with the same bits for every row count of at least 5
(1, 2 and 4 rows go through other kernels and can differ in the last bit). :func:`matmul_rows`
therefore computes such a product in pieces of at most :data:`PIECE_ROWS` rows, each at least
:data:`MIN_PIECE_ROWS`, so the result is bit-identical to the whole product wherever that one had
at least :data:`MIN_PIECE_ROWS` rows. That is a property of the BLAS build and the CPU, not a promise:
elsewhere the pieces may round the last bit differently, which moves a confidence by ~1e-16
(``tests/test_plan_fast_paths.py`` compares them to 1e-12; the record test allows 0.01).
"""

from __future__ import annotations

import functools

import numpy as np

#: Rows per piece (at most about this many).
PIECE_ROWS = 16
#: No piece is shorter than this; a product of fewer than 2 * PIECE_ROWS rows whose pieces would be
#: is left whole.
MIN_PIECE_ROWS = 5


@functools.lru_cache(maxsize=1024)
def _pieces(m: int) -> tuple[tuple[int, int], ...]:
    """:func:`row_pieces` of rows [0, m) (cached: called once per block in the hot loops)."""
    k = -(-m // PIECE_ROWS)
    if k <= 1 or m // k < MIN_PIECE_ROWS:
        return ((0, m),)
    edges = [(i * m) // k for i in range(k + 1)]
    return tuple(zip(edges[:-1], edges[1:]))


def row_pieces(start: int, stop: int) -> list[tuple[int, int]]:
    """Rows [start, stop) as consecutive (start, stop) pieces of at most about :data:`PIECE_ROWS`
    rows, each at least :data:`MIN_PIECE_ROWS` (nearly equal lengths); [(start, stop)] when the
    range is too short to split."""
    return [(start + a, start + b) for a, b in _pieces(int(stop - start))]


def matmul_rows(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B`` for a C-contiguous float64 A (m, k) and B (k, n) (any layout), computed piece by piece
    of :func:`row_pieces` into one (m, n) array: the same values as the whole product when
    m >= :data:`MIN_PIECE_ROWS` (see the module docstring), in less time."""
    pieces = _pieces(A.shape[0])
    if len(pieces) == 1:
        return A @ B
    out = np.empty((A.shape[0], B.shape[1]), dtype=np.result_type(A, B))
    for a, b in pieces:
        np.matmul(A[a:b], B, out=out[a:b])
    return out
