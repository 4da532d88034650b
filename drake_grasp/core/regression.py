"""Data-driven regression of grasp confidence over known grasps (paper Sec. III, Eq. 2-3).

    L(g, r)   = sum_h c_h N(g, h) / sum_h N(g, h)
    C(s|g, r) = min(L(g, r), c_h* N(g, h*)),   h* = argmax_h N(g, h)

Far from every known grasp the second term drives the confidence to 0 (0 / 0 is defined as 0):
empty regions are evidence of failure.

Two evaluation paths give the same numbers:

* ``method="dense"``: every (query, known) pair, in chunks; the exact reference.
* ``method="truncated"`` (default): only pairs within ``cutoff_sigmas`` (4 by default) in the
  index space ``e = [p / sigma_p, sqrt(kappa / 2) x]`` (x the approach axis). Because
  ``-log N >= |dp|^2 / (2 sigma_p^2) + kappa / 4 |dx|^2 = |de|^2 / 2``, every skipped pair has
  N < exp(-cutoff^2 / 2) = e^-8 = 3.4e-4: all pairs farther apart than ``cutoff * sigma_p``
  (4 cm) are skipped, and so are closer pairs whose approach directions differ enough. The
  pairs come from a ``scipy.spatial.cKDTree`` over ``e`` (``sparse_distance_matrix``) or from a
  uniform cell grid over the positions followed by the same test (O(1) per query at bounded
  density); ``index="auto"`` picks by size and density. On the pairs, the kernel follows from
  the index distance v and two quaternion dot products d1 = q_g.q_h, d2 = q_g.q_h' (q_h' the
  half-turned copy): ``log N = -v^2 / 2 - kappa min(d1^2, d2^2)`` (expand v^2 and use
  x_g.x_h = 2 (d1^2 + d2^2) - 1). The absolute error is at most (sum of skipped kernels) /
  (sum of kept ones). At object-scale density (~1000 grasps per 0.2 m object) the median
  query agrees with the dense path to ~1e-14, but a query with a known grasp just beyond the
  cutoff can differ by up to ~2e-4; ``cutoff_sigmas=6`` (skipped N < e^-18) brings every
  query within 1e-6, at about 3x the pairs. See the tests.

Optional cap (``max_neighbors=K``, off by default): each query keeps only its K nearest known
grasps in the index space among those within the cutoff. That is the truncated result whenever
at most K known grasps lie within the cutoff, and otherwise a result within a per-query bound
(``return_bound=True``; see ``GraspRegressor._capped``). It bounds the kernel work per query
for very dense known sets, at the price of that (reported) error.

For a rotationally symmetric model (``symmetry_axis``), the regression is the limit of a
regression against a densely rotated copy of the known set; see :mod:`.symmetry`. Its
truncated path keeps the (query, known) pairs within the cutoff in the 4-D reduced embedding
(:func:`.symmetry.index_embedding`, a lower bound on -2 log of the best rotated copy's N), so
every skipped pair has N < e^-8 under every rotation; each kept pair is integrated over the
whole circle, so the truncated path is the dense path restricted to those pairs.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from . import symmetry as _sym
from ._products import matmul_rows
from ._symmetry_kernels import stack_factors, sup_bounds, symmetric_brackets, symmetric_pair_terms
from ._validation import as_poses, as_vector, positive_scalar
from .neighbors import CellGrid
from .similarity import log_similarity_dense, quaternion_pair_features, unit_quaternions

#: Version of the regression's numbers: part of :meth:`GraspRegressor.fingerprint`, so caches of
#: :meth:`GraspRegressor.known_values` are recomputed when the computation changes.
KNOWN_VALUES_VERSION = 1

_METHODS = ("truncated", "dense")
_INDEXES = ("auto", "grid", "kdtree")
#: ``index="auto"`` uses the cell grid for large known sets (at least _GRID_MIN_KNOWN grasps)
#: of bounded density (at most _GRID_MAX_CANDIDATES grid candidates per query): there its O(1)
#: cost per query beats the k-d tree's O(log M). Small sets, and very dense ones where the
#: tree's pruning in the 6-D index space beats filtering grid candidates, use the k-d tree.
#: Both indexes return the same pairs; the thresholds only affect speed (measured crossovers).
_GRID_MIN_KNOWN = 20000
_GRID_MAX_CANDIDATES = 150
#: Queries handled per k-d tree call; bounds the memory of the pair list.
_QUERY_CHUNK = 4096
#: Elements of one dense (queries x known) block.
_DENSE_BLOCK = 1 << 22
#: Symmetric models with at most this many known grasps find candidate pairs by one matrix
#: product per block of queries (``index="auto"``); larger ones use a cell grid.
_SYM_BLOCK_MAX_KNOWN = 4096
#: (query x known) pairs handled per block on the symmetric path: small enough for the work
#: arrays to stay in cache.
_SYM_BLOCK_PAIRS = 1 << 15
#: (query x known) coefficients computed per set of matrix products on the symmetric path.
_SYM_MATMUL_PAIRS = 1 << 16
#: Queries per block on the symmetric path's grid and k-d tree modes.
_SYM_QUERY_BLOCK = 256


def _combine_terms(i, j, w_sum, w_max, c, n_query, tie_order=None):
    """Eq. 2-3 from per-pair kernel weights.

    Parameters
    ----------
    i, j : ndarray (P,)
        Query and known index of each pair.
    w_sum : ndarray (P,)
        Kernel weight entering the weighted average L.
    w_max : ndarray (P,)
        Kernel value used to pick h* and in c_h* N(g, h*).
    c : ndarray (M,)
        Known confidences, indexed like ``j``.
    tie_order : ndarray (M,), optional
        Original index of each known grasp; among equally similar grasps h* is the one with
        the lowest original index, as in the dense path. Default: ``j`` itself.

    Returns
    -------
    ndarray (n_query,)
    """
    S = np.bincount(i, weights=w_sum, minlength=n_query)
    A = np.bincount(i, weights=w_sum * c[j], minlength=n_query)
    second = _second_term(i, j, w_max, c, n_query, tie_order)
    with np.errstate(invalid="ignore", divide="ignore"):
        L = np.where(S > 0, A / np.where(S > 0, S, 1.0), 0.0)
    return np.minimum(L, second)


def _second_term(i, j, w_max, c, n_query, tie_order=None):
    """c_h* N(g, h*) of Eq. 3 per query (0 without pairs), h* the pair of largest ``w_max`` (ties:
    the lowest ``tie_order``, as numpy's argmax on the dense path)."""
    M = len(c)
    n_max = np.zeros(n_query)
    starts = None
    if len(i) and np.all(i[1:] >= i[:-1]):  # pairs grouped by query: segment reductions
        starts = np.flatnonzero(np.r_[True, i[1:] != i[:-1]])
        n_max[i[starts]] = np.maximum.reduceat(w_max, starts)
    else:
        np.maximum.at(n_max, i, w_max)
    # h*: the most similar known grasp; ties go to the lowest index (like numpy argmax).
    hit = np.flatnonzero(w_max == n_max[i])
    ih, jh = i[hit], j[hit]
    rank = jh if tie_order is None else tie_order[jh]
    best = np.full(n_query, M, dtype=np.intp)
    if starts is not None and len(ih):
        hs = np.flatnonzero(np.r_[True, ih[1:] != ih[:-1]])
        best[ih[hs]] = np.minimum.reduceat(rank, hs)
    else:
        np.minimum.at(best, ih, rank)
    c_star = np.zeros(n_query)
    sel = rank == best[ih]
    c_star[ih[sel]] = c[jh[sel]]
    return c_star * n_max


def _bracket_verdicts(second, A_lo, S_hi, A_hi, S_lo, tolerance: float):
    """(value (n,), settled (n,) bool) of the symmetric regression's bracket shortcut
    (``GraspRegressor._sym_solve``) from the per-query sums of the pair brackets: sum c_h lower_h,
    sum upper_h, sum c_h upper_h, sum lower_h, and the second term."""
    with np.errstate(invalid="ignore", divide="ignore"):
        L_lo = np.where(S_hi > 0, A_lo / np.where(S_hi > 0, S_hi, 1.0), 0.0)
    done = (L_lo >= second * (1.0 + 1e-7)) & (S_hi > 0)
    out = second.copy()
    if tolerance > 0 and not done.all():
        with np.errstate(invalid="ignore", divide="ignore"):
            L_hi = np.where(S_lo > 0, A_hi / np.where(S_lo > 0, S_lo, 1.0), 0.0)
        lo, hi = np.minimum(L_lo, second), np.minimum(L_hi, second)
        pinned = ~done & (S_lo > 0) & (hi - lo <= 2.0 * tolerance)
        out[pinned] = 0.5 * (lo[pinned] + hi[pinned])
        done |= pinned
    return out, done


class GraspRegressor:
    """Confidence regression over a fixed set of known grasps, with a prebuilt spatial index.

    Known grasps are precomputed offline per model, so building the index once and evaluating
    many query batches is the intended use; :func:`regress` is the one-shot functional form.
    An instance is a valid evaluator for :func:`~drake_grasp.core.combine` and
    :func:`~drake_grasp.core.robust`.

    Parameters
    ----------
    X_known : array_like (M, 4, 4) or GraspSet
        Known grasp poses in the model frame.
    c_known : array_like (M,), optional
        Their confidences; defaults to ``X_known.confidence`` when a GraspSet is given.
    sigma_p : float, default 0.01
        Positional bandwidth (m).
    kappa : float, default 10.0
        Orientation concentration.
    symmetry_axis : array_like (3,), optional
        Axis of rotational symmetry of the model, in the model frame, through its origin.
    cutoff_sigmas : float, default 4.0
        Truncation radius of the sparse path (in units of sigma_p for positions; see the
        module notes): skipped pairs have N < exp(-cutoff_sigmas^2 / 2).
    index : {"auto", "grid", "kdtree"}, default "auto"
        Spatial index of the sparse path: a uniform cell grid, a k-d tree, or whichever is
        expected to be faster for the data. They return the same pairs, so the choice affects
        speed only. On the symmetric path ``"auto"`` compares a block of queries with every
        known grasp by matrix products (model-sized sets, up to 4096 grasps) or uses a cell
        grid over (radius, height); the pairs kept are the same.
    max_neighbors : int, optional
        Optional cap of the truncated path (not the default, not for symmetric models): each
        query uses only its ``max_neighbors`` nearest known grasps in the index space
        [p / sigma_p, sqrt(kappa / 2) x] (position plus approach direction, the space of
        the truncation test) among those within the cutoff. The result is exactly the
        truncated one whenever at most ``max_neighbors`` known grasps lie within the cutoff
        of a query; otherwise its error is bounded per query (``return_bound=True``). The
        number of kernel pairs is then at most ``max_neighbors`` per query however dense the
        known set is, at the price of that (reported) error.
    leafsize : int, default 16
        Leaf size of the k-d trees.
    workers : int, default 1
        Threads used by k-d tree queries (1 keeps the timing single-core).
    """

    def __init__(self, X_known, c_known=None, sigma_p: float = 0.01, kappa: float = 10.0,
                 symmetry_axis=None, cutoff_sigmas: float = 4.0, index: str = "auto",
                 leafsize: int = 16, workers: int = 1, max_neighbors: int | None = None,
                 reuse_known: bool = True):
        if c_known is None:
            if not hasattr(X_known, "confidence"):
                raise ValueError("c_known is required unless X_known is a GraspSet")
            c_known = X_known.confidence
        self.X_known = as_poses(X_known, "X_known")
        self.c_known = as_vector(c_known, len(self.X_known), "c_known")
        self.sigma_p = positive_scalar(sigma_p, "sigma_p")
        self.kappa = positive_scalar(kappa, "kappa", allow_zero=True)
        self.cutoff_sigmas = positive_scalar(cutoff_sigmas, "cutoff_sigmas")
        if index not in _INDEXES:
            raise ValueError(f"index must be one of {_INDEXES}, got {index!r}")
        self.index = index
        self.leafsize = int(leafsize)
        self.workers = int(workers)
        self.symmetric = symmetry_axis is not None
        if max_neighbors is not None:
            if isinstance(max_neighbors, bool) or int(max_neighbors) != max_neighbors \
                    or max_neighbors < 1:
                raise ValueError(f"max_neighbors must be a positive integer, got "
                                 f"{max_neighbors!r}")
            if self.symmetric:
                raise ValueError("max_neighbors is not supported with symmetry_axis")
            max_neighbors = int(max_neighbors)
        self.max_neighbors = max_neighbors
        #: Diagnostics: (query, known) kernel pairs evaluated by the last call.
        self.last_pairs = 0
        #: Queries equal to a known grasp take its cached value (see :meth:`known_values`).
        self.reuse_known = bool(reuse_known)
        self._known_values = None
        self._match_keys = None
        self._built = False
        if self.symmetric:
            # The symmetry-reduced known set is built once: radius, height and the orientation
            # in the azimuthal frame (struct-of-arrays features), plus its 4-D index embedding.
            self._R_MA = _sym.axis_frame(symmetry_axis)
            self.symmetry_axis = self._R_MA[:, 2].copy()
            rho, z, Rc = _sym.reduce_poses(self.X_known, self._R_MA)
            self._sym_feat = _sym.features(rho, z, Rc, self.sigma_p)  # (11, M)
            self._sym_emb = _sym.index_embedding(rho, z, Rc, self.sigma_p, self.kappa)  # (M, 4)
        else:
            self.symmetry_axis = None

    def __len__(self) -> int:
        return len(self.c_known)

    @property
    def radius(self) -> float:
        """Positional truncation radius in metres (``cutoff_sigmas * sigma_p``)."""
        return self.cutoff_sigmas * self.sigma_p

    @property
    def max_confidence(self) -> float:
        """The largest value the regression can take: max(0, max c_known) (L is an average of the
        known confidences, c_h* N(g, h*) <= c_h*, and the result is 0 far from every known grasp)."""
        return float(max(0.0, self.c_known.max())) if len(self) else 0.0

    # -- reuse of the known grasps' own values -----------------------------------------------
    #: A query whose every pose entry is within this of a known grasp's is that known grasp.
    MATCH_TOL = 1e-9

    def known_values(self) -> np.ndarray:
        """The regression at each known grasp itself, (M,): computed once, then cached.

        A collaborative plan pools every detected model's own grasps, moved to the world, and
        evaluates them on that model again; with ``reuse_known`` (the default) such queries (every
        pose entry within :attr:`MATCH_TOL` of a known grasp, i.e. the known grasp up to the
        rounding of X_OW X_WO X_OG) take this cached value. It differs from evaluating the query
        itself by the regression's change over 1e-9 in the pose (log N moves by at most
        (cutoff / sigma_p * sqrt(3) + 9 kappa) * 1e-9 < 1e-6, so C by < 2e-6) plus, where a pair
        lies exactly at the truncation cutoff, the truncation's own bound.
        """
        if self._known_values is None:
            values, _ = self._evaluate(self.X_known, "truncated")
            values.flags.writeable = False
            self._known_values = values
        return self._known_values

    def fingerprint(self) -> str:
        """Hash of everything :meth:`known_values` depends on (known set, bandwidths, cutoff, axis,
        index mode and the version of this code), to key caches of its values across processes."""
        import hashlib

        h = hashlib.sha256()
        h.update(f"known-values v{KNOWN_VALUES_VERSION} {self.sigma_p!r} {self.kappa!r} {self.cutoff_sigmas!r} "
                 f"{self.index} {self.max_neighbors} {self.symmetric}".encode())
        for a in (self.X_known, self.c_known, self.symmetry_axis):
            if a is not None:
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.hexdigest()[:24]

    def set_known_values(self, values) -> None:
        """Install values of :meth:`known_values` computed before (e.g. cached on disk under
        :meth:`fingerprint`); shape (M,), finite."""
        v = np.array(as_vector(values, len(self), "values"), dtype=np.float64)
        v.flags.writeable = False
        self._known_values = v

    def match_known(self, X_query) -> np.ndarray:
        """(N,) index of the known grasp each query equals (every pose entry within
        :attr:`MATCH_TOL`), -1 where none."""
        return self._match_known(as_poses(X_query, "X_query"))

    def _match_known(self, Xq: np.ndarray) -> np.ndarray:
        """:meth:`match_known` of validated queries Xq (N, 4, 4)."""
        n, M = len(Xq), len(self)
        out = np.full(n, -1, dtype=np.intp)
        if n == 0 or M == 0:
            return out
        if self._match_keys is None:
            order = np.argsort(self.X_known[:, 0, 3], kind="stable")
            self._match_keys = (order, self.X_known[order, 0, 3])
        order, keys = self._match_keys
        tol = self.MATCH_TOL
        lo = np.searchsorted(keys, Xq[:, 0, 3] - tol, side="left")
        hi = np.searchsorted(keys, Xq[:, 0, 3] + tol, side="right")
        flat_q = Xq.reshape(n, 16)
        flat_k = self.X_known.reshape(M, 16)
        for off in range(int((hi - lo).max(initial=0))):
            todo = np.flatnonzero((out < 0) & (lo + off < hi))
            if not len(todo):
                break
            j = order[lo[todo] + off]
            same = np.abs(flat_q[todo] - flat_k[j]).max(axis=1) <= tol
            out[todo[same]] = j[same]
        return out

    def upper_bound(self, X_query, tight: bool = False, *, checked: bool = False) -> np.ndarray:
        """(N,) upper bounds of the regression at the queries: the cached value where a query is a
        known grasp (:meth:`known_values`); elsewhere, for a symmetric model with ``tight``, the
        second term of Eq. 3 over every known grasp, max_h c_h sup_delta N(g, R(delta) h) (closed
        form, no integral: :meth:`_sup_bound`), else :attr:`max_confidence`.

        ``checked=True``: X_query is already a float64 (N, 4, 4) array of rigid transforms (a
        caller that validated it, e.g. once per plan); the check is skipped."""
        Xq = X_query if checked else as_poses(X_query, "X_query")
        n = len(Xq)
        out = np.full(n, self.max_confidence)
        if n == 0 or len(self) == 0:
            return out
        rest = np.arange(n)
        if self.reuse_known and self.max_neighbors is None:
            j = self._match_known(Xq)
            hit = j >= 0
            if hit.any():
                out[hit] = self.known_values()[j[hit]]
                rest = np.flatnonzero(~hit)
        if tight and self.symmetric and len(rest):
            out[rest] = np.minimum(out[rest], self._sup_bound(Xq[rest]))
        return out

    def _sup_bound(self, Xq) -> np.ndarray:
        """An upper bound of Eq. 3 from its second term alone: c_h* sup_delta N(g, R(delta) h*).

        C = min(L, c_h* N(g, h*)) <= c_h* N(g, h*), with h* the most similar known grasp (the
        truncated path keeps every pair whose supremum reaches exp(-cutoff^2 / 2), so when the best
        supremum over *all* known grasps does, it is h*'s). The supremum over rotations is closed
        form (module :mod:`.symmetry`): log sup N = max over s = +-1 of (k0 + s g A2) +
        |(a + s g B2, b + s g C2)|, each coefficient bilinear in per-grasp features, so each query
        takes one compiled loop over the known set (:func:`._symmetry_kernels.sup_bounds`), with no
        quadrature. Rounding is covered by margins: the confidence taken is the largest among the
        known grasps within 1e-9 (in log N) of the best, the supremum is raised by 1e-9 in log,
        and below the cutoff the largest confidence of all is used.
        """
        self.build_index()
        c = self._sym_c_s
        _, _, Qf = self._sym_queries(Xq)
        margin = 1e-9
        # One compiled pass per query over the known grasps (see ._symmetry_kernels).
        return sup_bounds(Qf, self._sym_factors, c, 0.25 * self.kappa, margin,
                          -0.5 * self.cutoff_sigmas ** 2 + margin, float(max(0.0, c.max())))

    def _sym_queries(self, Xq):
        """The queries' reduced features Fq (11, n) (heights relative to the known set's mean), index
        embeddings (n, 4) and bilinear factors in the compiled passes' layout (n, 19)."""
        rho_q, z_q, Rc_q = _sym.reduce_poses(Xq, self._R_MA)
        Fq = _sym.features(rho_q, z_q, Rc_q, self.sigma_p)
        Fq[1] -= self._sym_z0
        eq = np.ascontiguousarray(_sym.index_embedding(rho_q, z_q, Rc_q, self.sigma_p, self.kappa))
        return Fq, eq, stack_factors(_sym.bilinear_features(Fq, self.kappa, "query"))

    # -- index -------------------------------------------------------------------------------
    def build_index(self) -> "GraspRegressor":
        """Build the spatial index of the truncated path now (otherwise built on first use)."""
        if self._built or len(self) == 0:
            return self
        if self.symmetric:
            self._build_symmetric_index()
        else:
            p = self.X_known[:, :3, 3]
            self._grid = CellGrid(p, self.radius)
            order = self._grid.order
            # Known grasps are stored in grid order so that the gathers of neighbouring
            # candidates touch neighbouring memory.
            self._order = order
            self._emb = np.ascontiguousarray(self._embed(self.X_known[order]))  # (M, 6)
            self._featT = np.ascontiguousarray(
                quaternion_pair_features(self.X_known[order, :3, :3]).T)  # (8, M)
            self._c_sorted = self.c_known[order]
            self._tree = (cKDTree(self._emb, leafsize=self.leafsize)
                          if self.index in ("auto", "kdtree") else None)
        self._built = True
        return self

    # -- evaluation --------------------------------------------------------------------------
    def __call__(self, X_query, method: str = "truncated", return_bound: bool = False,
                 tolerance: float = 0.0, *, checked: bool = False):
        """Regressed confidence of each query grasp.

        Parameters
        ----------
        X_query : array_like (N, 4, 4) or (4, 4), or GraspSet
            Query poses, in the model frame.
        method : {"truncated", "dense"}
        return_bound : bool, default False
            Also return, per query, a bound on the difference from the exact truncated value
            (non-zero only with ``max_neighbors``, where a query had more known grasps within
            the cutoff than the cap).
        tolerance : float, default 0
            Symmetric models only: a query whose value the closed-form brackets of its pair
            integrals already pin to an interval at most ``2 * tolerance`` wide gets the interval's
            midpoint, within ``tolerance`` of the computed value, without quadrature (see
            :meth:`_sym_solve`). 0: every value computed. Queries equal to a known grasp take its
            cached value (:meth:`known_values`, always computed with 0).
        checked : bool, default False
            True: X_query is already a float64 (N, 4, 4) array of rigid transforms (validated by
            the caller, e.g. once per plan); the check is skipped.

        Returns
        -------
        ndarray (N,)
            Confidences. With ``return_bound``, a tuple (confidences, bounds).
        """
        if method not in _METHODS:
            raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
        Xq = X_query if checked else as_poses(X_query, "X_query")
        n = len(Xq)
        self.last_pairs = 0
        if (self.reuse_known and method == "truncated" and self.max_neighbors is None and n
                and len(self)):
            j = self._match_known(Xq)
            hit = j >= 0
            if hit.any():
                out = np.empty(n)
                out[hit] = self.known_values()[j[hit]]
                self.last_pairs = 0
                rest = np.flatnonzero(~hit)
                if len(rest):
                    out[rest], _ = self._evaluate(Xq[rest], method, tolerance)
                return (out, np.zeros(n)) if return_bound else out
        out, bound = self._evaluate(Xq, method, tolerance)
        return (out, bound) if return_bound else out

    def _evaluate(self, Xq, method, tolerance: float = 0.0):
        """(values, bounds) of validated queries Xq, computed (no reuse of known values)."""
        n = len(Xq)
        bound = np.zeros(n)
        if n == 0 or len(self) == 0:
            out = np.zeros(n)
        elif self.symmetric:
            out = self._symmetric(Xq, method, float(tolerance))
        elif method == "dense":
            out = self._dense(Xq)
            self.last_pairs = n * len(self)
        else:
            self.build_index()
            out = np.empty(n)
            for s in range(0, n, _QUERY_CHUNK):
                sl = slice(s, s + _QUERY_CHUNK)
                if self.max_neighbors:
                    out[sl], bound[sl] = self._capped(Xq[sl])
                else:
                    out[sl] = self._truncated(Xq[sl])
        return out, bound

    def pairs(self, X_query):
        """Truncated (query, known) pairs and squared index distances (non-symmetric path).

        Returns
        -------
        i : ndarray (P,)
            Query indices.
        k : ndarray (P,)
            Known indices in index order (``self._order[k]`` is the index in ``X_known``).
        v2 : ndarray (P,)
            Squared distances in the index space [p / sigma_p, sqrt(kappa / 2) x], all
            <= ``cutoff_sigmas**2``.
        """
        if self.symmetric:
            raise ValueError("pairs() is defined for the non-symmetric path only")
        return self._pairs(as_poses(X_query, "X_query"))

    def _embed(self, X):
        """Index coordinates [p / sigma_p, sqrt(kappa / 2) x], shape (N, 6)."""
        return np.hstack([X[:, :3, 3] * (1.0 / self.sigma_p),
                          np.sqrt(self.kappa / 2.0) * X[:, :3, 0]])

    def _pairs(self, Xq):
        self.build_index()
        eq = self._embed(Xq)
        c = self.cutoff_sigmas
        use_grid = self.index == "grid"
        if use_grid or (self.index == "auto" and len(self) >= _GRID_MIN_KNOWN):
            qi, lo, lengths = self._grid.ranges(Xq[:, :3, 3])
            if self.index == "auto":
                use_grid = (len(self) >= _GRID_MIN_KNOWN
                            and lengths.sum() <= _GRID_MAX_CANDIDATES * len(Xq))
        if use_grid:
            i, k = CellGrid.expand(qi, lo, lengths)
            diff = np.take(self._emb, k, axis=0)
            diff -= np.take(eq, i, axis=0)
            diff *= diff
            v2 = diff.sum(axis=1)
            keep = v2 <= c * c
            return i[keep], k[keep], v2[keep]
        res = cKDTree(eq, leafsize=self.leafsize).sparse_distance_matrix(
            self._tree, c, output_type="ndarray")
        v = np.ascontiguousarray(res["v"])
        return (np.ascontiguousarray(res["i"], dtype=np.intp),
                np.ascontiguousarray(res["j"], dtype=np.intp), v * v)

    def _truncated(self, Xq):
        n = len(Xq)
        i, k, v2 = self._pairs(Xq)
        self.last_pairs += len(i)
        N = self._kernel(Xq, i, k, v2)
        return _combine_terms(i, k, N, N, self._c_sorted, n, tie_order=self._order)

    def _kernel(self, Xq, i, k, v2):
        """N(g_i, h_k) of index pairs from their squared index distances v2."""
        # Struct-of-arrays gathers (one contiguous row per quaternion component) keep the
        # per-pair work to a handful of streaming numpy operations.
        G = np.take(unit_quaternions(Xq[:, :3, :3]).T, i, axis=1)  # (4, P)
        H = np.take(self._featT, k, axis=1)  # (8, P)
        d1 = G[0] * H[0] + G[1] * H[1] + G[2] * H[2] + G[3] * H[3]
        dd = G[0] * H[4] + G[1] * H[5] + G[2] * H[6] + G[3] * H[7]
        d1 *= d1
        dd *= dd
        # log N = -v^2 / 2 - kappa min(d1^2, d2^2): see the module docstring.
        logn = np.minimum(d1, dd, out=d1)
        logn *= -self.kappa
        logn -= 0.5 * v2
        return np.exp(logn, out=logn)

    def _capped(self, Xq):
        """Truncated regression over at most ``max_neighbors`` nearest known grasps per query.

        The K nearest known grasps in the index space (k-d tree), among those within the
        cutoff, are exactly the truncated path's pairs whenever at most K lie within the
        cutoff. Otherwise every skipped pair is at least as far (index distance) as the K-th
        kept one, d_K, so its kernel is below B = exp(-d_K^2 / 2), and there are at most
        (cell-grid candidates - K) of them (the grid's positional candidates contain the
        cutoff ball). With D = that count x B and S the kept kernel sum, the skipped mass
        changes L by at most (c_max - c_min) D / (S + D) and c_h* N(g, h*) by at most
        max|c| B; hence the bound on C, which is 0 when the K-th slot is empty or no grid
        candidate is left over.
        """
        n, K, M = len(Xq), self.max_neighbors, len(self)
        if self._tree is None:
            self._tree = cKDTree(self._emb, leafsize=self.leafsize)
        eq = self._embed(Xq)
        c = self.cutoff_sigmas
        dist, idx = self._tree.query(eq, k=K, distance_upper_bound=c * (1 + 1e-12),
                                     workers=self.workers)
        dist, idx = dist.reshape(n, K), idx.reshape(n, K)
        valid = (idx < M) & (dist <= c)  # the truncated path's pairs: distance <= cutoff
        i = np.nonzero(valid)[0]  # row-major: grouped by query
        k = idx[valid]
        self.last_pairs += len(i)
        N = self._kernel(Xq, i, k, dist[valid] ** 2)
        out = _combine_terms(i, k, N, N, self._c_sorted, n, tie_order=self._order)
        bound = np.zeros(n)
        full = np.flatnonzero(valid[:, K - 1])
        if len(full):
            qi, _, lengths = self._grid.ranges(Xq[full, :3, 3])
            n_cand = np.bincount(qi, weights=lengths, minlength=len(full))
            n_drop = np.maximum(n_cand - K, 0.0)
            B = np.exp(-0.5 * dist[full, K - 1] ** 2)
            D = n_drop * B
            S = np.bincount(i, weights=N, minlength=n)[full]
            cs = self._c_sorted
            spread, top = float(cs.max() - cs.min()), float(np.abs(cs).max())
            with np.errstate(invalid="ignore", divide="ignore"):
                b_L = spread * np.where(D > 0, D / (S + D), 0.0)
            bound[full] = np.where(n_drop > 0, np.maximum(b_L, top * B), 0.0)
        return out, bound

    def _dense(self, Xq):
        M = len(self)
        out = np.empty(len(Xq))
        rows = max(1, _DENSE_BLOCK // M)
        for s in range(0, len(Xq), rows):
            N = np.exp(log_similarity_dense(Xq[s:s + rows], self.X_known, self.sigma_p,
                                            self.kappa))
            S = N.sum(axis=1)
            A = N @ self.c_known
            k = np.argmax(N, axis=1)
            n_star = N[np.arange(len(N)), k]
            with np.errstate(invalid="ignore", divide="ignore"):
                L = np.where(S > 0, A / np.where(S > 0, S, 1.0), 0.0)
            out[s:s + rows] = np.minimum(L, self.c_known[k] * n_star)
        return out

    # -- rotationally symmetric models ----------------------------------------------------------
    def _sym_mode(self) -> str:
        if self.index == "auto":
            return "block" if len(self) <= _SYM_BLOCK_MAX_KNOWN else "grid"
        return self.index

    def _build_symmetric_index(self):
        """Candidate search over the 4-D reduced embedding (see :func:`.symmetry.index_embedding`).

        ``block``: every (query, known) embedding distance from one matrix product per block of
        queries (fastest for the few hundred to few thousand grasps of one model); ``grid``: a
        cell grid over (radius, height), O(1) candidates per query at bounded density;
        ``kdtree``: a k-d tree over the embedding. All three then keep the same pairs.
        """
        mode = self._sym_mode()
        M = len(self)
        self._sym_order = np.arange(M)
        if mode == "grid":
            pts = np.zeros((M, 3))
            pts[:, :2] = self._sym_emb[:, :2] * self.sigma_p  # (rho, z) in metres
            self._sym_grid = CellGrid(pts, self.radius)
            self._sym_order = self._sym_grid.order
        elif mode == "kdtree":
            self._sym_tree = cKDTree(self._sym_emb, leafsize=self.leafsize)
        o = self._sym_order
        self._sym_feat_s = np.ascontiguousarray(self._sym_feat[:, o])
        # Heights relative to the known set's mean keep the expanded squares of the bilinear
        # form well conditioned (the kernel only depends on height differences).
        self._sym_z0 = float(self._sym_feat_s[1].mean())
        self._sym_feat_s[1] -= self._sym_z0
        self._sym_emb_s = np.ascontiguousarray(self._sym_emb[o])
        self._sym_emb_sq = (self._sym_emb_s ** 2).sum(axis=1)
        self._sym_c_s = self.c_known[o]
        self._sym_c_nonneg = bool(np.all(self._sym_c_s >= 0))
        self._sym_bilinear = _sym.bilinear_features(self._sym_feat_s, self.kappa, "known")
        # The same factors in the compiled passes' layout, (19, M).
        self._sym_factors = np.ascontiguousarray(stack_factors(self._sym_bilinear).T)

    def _sym_candidates(self, eq):
        """(query, known) pairs, known in index order, whose embedding distance is within the
        cutoff, grouped by query."""
        c2 = self.cutoff_sigmas ** 2
        if self._sym_mode() == "kdtree":
            res = cKDTree(eq, leafsize=self.leafsize).sparse_distance_matrix(
                self._sym_tree, np.sqrt(c2), output_type="ndarray")
            i, k = res["i"].astype(np.intp), res["j"].astype(np.intp)
            o = np.lexsort((k, i))  # grouped by query
            return i[o], k[o]
        pts = np.zeros((len(eq), 3))
        pts[:, :2] = eq[:, :2] * self.sigma_p
        i, k = self._sym_grid.candidates(pts)
        diff = np.take(self._sym_emb_s, k, axis=0)
        diff -= np.take(eq, i, axis=0)
        diff *= diff
        keep = diff.sum(axis=1) <= c2
        return i[keep], k[keep]

    def _symmetric(self, Xq, method, tolerance: float = 0.0):
        n = len(Xq)
        self.build_index()
        Fq, eq, Qf = self._sym_queries(Xq)
        out = np.empty(n)
        if method == "truncated" and self._sym_mode() == "block" and self._sym_c_nonneg:
            # The shortcut's brackets for every query in one compiled pass over the known grasps
            # (._symmetry_kernels); only the queries they do not settle get the pair integrals.
            c2 = float(self.cutoff_sigmas ** 2)
            second, A_lo, S_hi, A_hi, S_lo, pairs = symmetric_brackets(
                Qf, self._sym_factors, eq, self._sym_emb_s, self._sym_emb_sq, c2, self._sym_c_s, self._sym_order,
                0.25 * self.kappa, *_sym.I0E_TABLE)
            self.last_pairs += pairs
            out, done = _bracket_verdicts(second, A_lo, S_hi, A_hi, S_lo, tolerance)
            rest = np.flatnonzero(~done)
            if len(rest):  # the same pairs and coefficients, for the pair integrals
                qi, ki, terms = symmetric_pair_terms(Qf[rest], self._sym_factors, eq[rest], self._sym_emb_s,
                                                     self._sym_emb_sq, c2)
                out[rest] = self._sym_integrate(list(terms), qi, ki, len(rest)) if len(qi) else 0.0
        elif method == "dense" or self._sym_mode() == "block":
            out = self._sym_blocks(Fq, eq, method, tolerance)
        else:
            i, k = self._sym_candidates(eq)
            edges = np.r_[np.arange(0, n, _SYM_QUERY_BLOCK), n]
            starts = np.searchsorted(i, edges)
            for s, e, p0, p1 in zip(edges[:-1], edges[1:], starts[:-1], starts[1:]):
                ib, kb = i[p0:p1], k[p0:p1]
                terms = _sym.pair_terms(np.take(Fq, ib, axis=1),
                                        np.take(self._sym_feat_s, kb, axis=1), self.kappa)
                out[s:e] = self._sym_solve(terms, ib - s, kb, e - s, tolerance)
        return out

    def _sym_blocks(self, Fq, eq, method, tolerance: float = 0.0):
        """Eq. 2-3 for queries with features Fq (11, n) and embeddings eq (n, 4), against every known
        grasp in blocks of queries (``method`` "dense": every pair; "truncated": those within the cutoff)."""
        n, M = Fq.shape[1], len(self)
        out = np.empty(n)
        # The six pair coefficients of a block of queries against every known grasp are
        # six small matrix products, and so is the embedding distance of the truncation.
        Qf = _sym.bilinear_features(Fq, self.kappa, "query")
        c2 = self.cutoff_sigmas ** 2
        rows = max(1, _SYM_MATMUL_PAIRS // M)
        for s in range(0, n, rows):
            nq = min(n, s + rows) - s
            # (products in pieces of rows: faster, the same values; see ._products)
            terms = [matmul_rows(Q[s:s + nq], K.T).ravel() for Q, K in zip(Qf, self._sym_bilinear)]
            if method == "dense":  # every pair, whole circle: exact up to quadrature
                flat = np.arange(nq * M)
            else:
                e = eq[s:s + nq]
                d2 = matmul_rows(e, self._sym_emb_s.T)
                d2 *= -2.0
                d2 += (e * e).sum(axis=1)[:, None]
                d2 += self._sym_emb_sq
                flat = np.flatnonzero(d2.ravel() <= c2)
                terms = [t[flat] for t in terms]
            qi, ki = np.divmod(flat, M)
            out[s:s + nq] = self._sym_solve(terms, qi, ki, nq, tolerance)
        return out

    def _sym_solve(self, terms, i, k, n, tolerance: float = 0.0):
        """Eq. 2-3 for n queries from pair coefficients (i local query, k known index, grouped by
        query).

        Shortcut, exact: C = min(L, c_h* N(g, h*)) is the second term whenever L reaches it. Each pair
        integral lies in closed-form brackets, max(F_a, F_b) <= I <= F_a + F_b
        (:func:`.symmetry.branch_brackets`), so with non-negative confidences L >= sum_h c_h
        lower_h / sum_h upper_h; a query whose bound exceeds its second term (by a relative 1e-7,
        above the quadrature's 1e-8) gets the second term, computed from the same suprema as the
        full path.

        Brackets (``tolerance > 0``): with the same brackets L <= sum_h c_h upper_h / sum_h lower_h
        too, so C = min(L, c_h* N(g, h*)) lies in [min(L_lo, second), min(L_hi, second)]; a query
        whose interval is at most ``2 * tolerance`` wide gets its midpoint, within ``tolerance`` of
        C (plus rounding; the quadrature's own 1e-8 relative error aside). Only the other queries'
        pairs are integrated.
        """
        self.last_pairs += len(i)
        c = self._sym_c_s
        if len(i) == 0:
            return np.zeros(n)
        if self._sym_c_nonneg:
            lsup, lower, upper = _sym.branch_brackets(*terms, self.kappa)
            second = _second_term(i, k, np.exp(lsup), c, n, tie_order=self._sym_order)
            A_lo = np.bincount(i, weights=lower * c[k], minlength=n)
            S_hi = np.bincount(i, weights=upper, minlength=n)
            A_hi = np.bincount(i, weights=upper * c[k], minlength=n)
            S_lo = np.bincount(i, weights=lower, minlength=n)
            out, done = _bracket_verdicts(second, A_lo, S_hi, A_hi, S_lo, tolerance)
            if done.all():
                return out
            if done.any():
                keep = ~done[i]
                queries = np.flatnonzero(~done)
                local = np.full(n, -1, dtype=np.intp)
                local[queries] = np.arange(len(queries))
                out[queries] = self._sym_integrate([t[keep] for t in terms], local[i[keep]], k[keep],
                                                   len(queries))
                return out
        return self._sym_integrate(terms, i, k, n)

    def _sym_integrate(self, terms, i, k, n):
        """Eq. 2-3 with every pair integral (quadrature of the short-arc corrections)."""
        acc = _sym.PairIntegrals(self.kappa)
        for b in range(0, len(i), _SYM_BLOCK_PAIRS):
            acc.add(*(t[b:b + _SYM_BLOCK_PAIRS] for t in terms))
        integral, log_sup = acc.solve()
        return _combine_terms(i, k, integral, np.exp(log_sup), self._sym_c_s, n,
                              tie_order=self._sym_order)


def regress(X_query, X_known, c_known=None, sigma_p: float = 0.01, kappa: float = 10.0,
            symmetry_axis=None, method: str = "truncated", cutoff_sigmas: float = 4.0,
            index: str = "auto", max_neighbors: int | None = None) -> np.ndarray:
    """Regressed confidence C(s|g, r) of query grasps from known grasps (Eq. 2-3).

    Parameters
    ----------
    X_query : array_like (N, 4, 4) or (4, 4), or GraspSet
        Query grasp poses, in the model frame.
    X_known : array_like (M, 4, 4), or GraspSet
        Known grasp poses, in the model frame.
    c_known : array_like (M,), optional
        Known confidences (default: ``X_known.confidence`` for a GraspSet).
    sigma_p, kappa : float
        Kernel bandwidths, see :func:`~drake_grasp.core.similarity`.
    symmetry_axis : array_like (3,), optional
        Rotational symmetry axis of the model (model frame, through the origin). The result is
        then the regression against a densely rotated copy of the known set, and is invariant
        to rotating a query about the axis.
    method : {"truncated", "dense"}
        Sparse k-d tree evaluation (fast) or every pair (exact reference).
    cutoff_sigmas : float, default 4.0
        Truncation of the sparse path: pairs farther apart than cutoff_sigmas * sigma_p are
        ignored (and closer ones whose kernel is provably below exp(-cutoff_sigmas^2 / 2)).
    index : {"auto", "grid", "kdtree"}
        Spatial index of the sparse path (speed only; same result).
    max_neighbors : int, optional
        Optional cap of the truncated path, see :class:`GraspRegressor`.

    Returns
    -------
    ndarray (N,)
        Confidences; 0 far from every known grasp.

    Notes
    -----
    This builds an index on every call; to evaluate many batches against the same known
    grasps, build a :class:`GraspRegressor` once.
    """
    reg = GraspRegressor(X_known, c_known, sigma_p=sigma_p, kappa=kappa,
                         symmetry_axis=symmetry_axis, cutoff_sigmas=cutoff_sigmas, index=index,
                         max_neighbors=max_neighbors)
    return reg(X_query, method=method)
