"""Truncated distance fields of the object models, cached on disk, packed for vectorised lookups.

The recognizer (:mod:`drake_grasp.recognition.recognizer`) scores a point cluster against a model by the mean
truncated distance from the points to the model surface (the original ROS
tabletop object detector). Looking that distance up in a precomputed grid is what makes fitting ~90
models per cluster cheap. Each field is

* a regular grid of cell centres in the model frame O (2 mm cells) covering the mesh's bounding box
  grown by the truncation distance (5 cm) sideways and upwards, and by two cells downwards (points
  are never below the table, which is O's z = 0 plane);
* the **unsigned** distance from each cell centre to the mesh surface, truncated at 5 cm and
  quantised to ``uint8`` (0.2 mm steps): 73 MB for the 87-model database instead of 290 MB as
  float32, well below the stereo noise and the cell size in precision.

The surface is sampled every 3 mm (as the original) plus every triangle's centroid. Within 8 mm of
the surface (where the score is decided) each cell gets the exact distance to the nearest of the
candidate triangles of its nearest samples (mean error 0.06-0.18 mm against trimesh's exact
point-mesh distance, at most ~1 mm right at the surface where trilinear interpolation rounds the
kink of an unsigned distance). Further out the distance is to the sample found by scipy's Euclidean
distance transform (its nearest occupied cell; ~0.3 mm too long on average, where only the pull
towards the surface matters). Building takes ~0.2-1.5 s per model (~27 s of CPU for the database in one process).

Fields are cached under ``paths.cache_dir() / "distance_fields"`` as ``.npy`` grids with ``.json``
headers, named by the model, the SHA-256 of the mesh file and a hash of the field parameters, so a
changed mesh or changed parameters build a new field (the stale one is deleted), and loading all 87
takes ~0.2 s (memory-mapped, copied once into the bank).

:class:`FieldBank` concatenates many fields into one flat array so a single vectorised trilinear
lookup serves every (model, hypothesis, point) triple at once.
"""

from __future__ import annotations

import dataclasses as dc
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from drake_grasp import paths

#: Bump when the way fields are computed or stored changes: old cache files are then ignored.
FIELD_FORMAT_VERSION = 2
CACHE_SUBDIR = "distance_fields"
_QMAX = 255  # uint8 quantisation: value q means q / 255 * truncation


@dc.dataclass(frozen=True)
class DistanceFieldParams:
    """How a field is computed (defaults: the original implementation's).

    Attributes
    ----------
    cell_size : grid spacing (m).
    truncation : distances are clipped at this value (m); the grid extends this far beyond the mesh.
    sample_spacing : spacing of the surface samples used to find candidate triangles (m).
    below_cells : cells kept below the model's lowest point (z = 0, the table): points never go there.
    exact_band : cells closer than this to the surface get exact point-triangle distances (m).
    candidates : nearest surface samples whose triangles are tested per cell in the exact band.
    seed : surface sampling seed.
    """

    cell_size: float = 0.002
    truncation: float = 0.05
    sample_spacing: float = 0.003
    below_cells: int = 2
    exact_band: float = 0.008
    candidates: int = 6
    seed: int = 0

    def key(self) -> str:
        """Short hash of the parameters (and the storage format) for cache file names."""
        text = json.dumps({"v": FIELD_FORMAT_VERSION, **dc.asdict(self)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


@dc.dataclass(frozen=True, eq=False)
class DistanceField:
    """Truncated unsigned distance to a mesh surface on a regular grid in the model frame O.

    Attributes
    ----------
    grid : (nx, ny, nz) uint8 quantised distances; ``grid * scale`` is in metres.
    origin : (3,) position in O of the centre of cell (0, 0, 0) (m).
    cell_size : grid spacing (m).
    truncation : distance returned for every point outside the grid or farther than this (m).
    mesh_sha256 : SHA-256 of the mesh file the field was built from ("" if built from memory).
    name : model name (informational).
    """

    grid: np.ndarray
    origin: np.ndarray
    cell_size: float
    truncation: float
    mesh_sha256: str = ""
    name: str = ""

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.grid.shape)

    @property
    def scale(self) -> float:
        """Metres per quantisation step."""
        return self.truncation / _QMAX

    @property
    def nbytes(self) -> int:
        return int(self.grid.nbytes)

    def distance(self, p_OQ: np.ndarray) -> np.ndarray:
        """Trilinearly interpolated truncated distance (m) at (N, 3) points in frame O -> (N,)."""
        bank = FieldBank.from_fields([self])
        return bank.lookup(np.zeros(len(p_OQ), np.intp), np.asarray(p_OQ, float))[0]

    def distance_and_gradient(self, p_OQ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances (N,) and their gradients (N, 3) in frame O at (N, 3) points in frame O."""
        bank = FieldBank.from_fields([self])
        d, g = bank.lookup(np.zeros(len(p_OQ), np.intp), np.asarray(p_OQ, float), gradient=True)
        return d, g


# ---------------------------------------------------------------------------------------------------
# Building


def mesh_file_sha256(path: Path) -> str:
    """SHA-256 of a mesh file's bytes (the cache key: any edit to the mesh rebuilds its field)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _surface_candidates(mesh: trimesh.Trimesh, params: DistanceFieldParams) -> tuple[np.ndarray, np.ndarray]:
    """Points on the surface, each with the index of its triangle: (K, 3), (K,).

    Even samples every ``sample_spacing`` plus every triangle's centroid, so that small triangles
    (fine tessellation, sharp features) are represented even where the even sampling skips them.
    """
    count = max(16, int(np.ceil(mesh.area / params.sample_spacing**2)))
    samples, faces = trimesh.sample.sample_surface_even(
        mesh, count, radius=0.5 * params.sample_spacing, seed=params.seed
    )
    points = np.concatenate([samples, mesh.triangles_center])
    face_ids = np.concatenate([faces, np.arange(len(mesh.faces))])
    return points, face_ids.astype(np.intp)


#: Band cells handled together by :func:`_near_band`: bounds its temporaries (a piece's candidate
#: triangles are ~7 MB) instead of holding the whole band's at once; any size gives the same grid.
_BAND_PIECE = 16384


def _near_band(cells: np.ndarray, far: np.ndarray, origin: np.ndarray, h: float, shape, tree: cKDTree, k: int,
               face_ids: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Distances of the band cells ``cells`` (flat indices): the smaller of their far-field value ``far``
    and the exact distance to the triangles of their ``k`` nearest surface samples."""
    p_band = origin + h * np.column_stack(np.unravel_index(cells, shape))
    _, nearest = tree.query(p_band, k=k)
    nearest = nearest.reshape(len(p_band), k)
    tris = np.sort(face_ids[nearest], axis=1)
    fresh = np.ones(tris.shape, bool)
    fresh[:, 1:] = tris[:, 1:] != tris[:, :-1]
    cell_of = np.nonzero(fresh)[0]
    tri_of = tris[fresh]
    p_pair = p_band[cell_of]
    closest = trimesh.triangles.closest_point(triangles[tri_of], p_pair)
    pair_d = np.linalg.norm(closest - p_pair, axis=1)
    exact = np.full(len(p_band), np.inf)
    if len(cell_of):  # cell_of is sorted: the minimum per cell is a segment reduction
        starts = np.flatnonzero(np.r_[True, cell_of[1:] != cell_of[:-1]])
        exact[cell_of[starts]] = np.minimum.reduceat(pair_d, starts)
    return np.minimum(far, exact)  # a sample can only over-estimate the distance


def build_distance_field(
    mesh: trimesh.Trimesh, params: DistanceFieldParams = DistanceFieldParams(), *, name: str = "",
    mesh_sha256: str = "",
) -> DistanceField:
    """Compute the truncated distance field of a mesh given in its object frame O.

    Parameters
    ----------
    mesh : triangle mesh in frame O (metres; the lowest point at z = 0 for a database model).
    params : grid and sampling parameters.
    name, mesh_sha256 : recorded in the result.

    Returns
    -------
    DistanceField whose grid covers the mesh bounds grown by ``truncation`` in x, y and +z and by
    ``below_cells`` cells in -z.
    """
    if len(mesh.faces) == 0:
        raise ValueError(f"mesh {name!r} has no triangles")
    h, trunc = params.cell_size, params.truncation
    lo, hi = np.asarray(mesh.bounds[0], float), np.asarray(mesh.bounds[1], float)
    margin_lo = np.array([trunc, trunc, params.below_cells * h])
    origin = lo - margin_lo
    shape = np.ceil((hi + trunc - origin) / h).astype(int) + 1
    axes = [origin[i] + h * np.arange(shape[i]) for i in range(3)]

    points, face_ids = _surface_candidates(mesh, params)
    # Far field: a Euclidean distance transform finds, for every cell, the nearest cell holding a
    # surface point; the distance is then taken to that cell's point itself (error well below a cell,
    # and only where the pull towards the surface matters, not the score's fine detail).
    cells = np.clip(np.round((points - origin) / h).astype(np.intp), 0, shape - 1)
    occupied = np.ones(shape, bool)
    occupied[cells[:, 0], cells[:, 1], cells[:, 2]] = False
    owner = np.full(shape, -1, np.int32)  # one surface point per occupied cell
    owner[cells[:, 0], cells[:, 1], cells[:, 2]] = np.arange(len(points), dtype=np.int32)
    nearest_cell = ndimage.distance_transform_edt(occupied, return_distances=False, return_indices=True)
    src = owner[nearest_cell[0], nearest_cell[1], nearest_cell[2]]
    del nearest_cell
    # |centre - point| axis by axis, summed in norm's order (x, y, z): the same floats as
    # np.linalg.norm over a stacked (nx, ny, nz, 3) grid of centres, without building it.
    dist = None
    for i in range(3):
        d = points[:, i][src]
        d -= axes[i].reshape([-1 if j == i else 1 for j in range(3)])
        d *= d
        dist = d if dist is None else np.add(dist, d, out=dist)
    np.sqrt(dist, out=dist)
    del src, d

    # Near band: exact distance to the best candidate triangle (those of the nearest surface points;
    # duplicates removed, since neighbouring samples often lie on the same triangle). Done in pieces
    # of _BAND_PIECE cells: every step is per cell (a k-d tree query, a row sort, trimesh's
    # closest_point row by row, a per-cell minimum), so the pieces give the same floats as one pass
    # over the whole band, with arrays that stay in the cache.
    band = np.flatnonzero(dist.ravel() < params.exact_band)
    k = min(params.candidates, len(points))
    tree = cKDTree(points)
    triangles = mesh.triangles
    flat = dist.reshape(-1)
    for s in range(0, len(band), _BAND_PIECE):
        cells_s = band[s:s + _BAND_PIECE]
        flat[cells_s] = _near_band(cells_s, flat[cells_s], origin, h, shape, tree, k, face_ids, triangles)
    np.minimum(dist, trunc, out=dist)
    # round(dist / trunc * _QMAX) in place: the same operations in the same order, no temporaries.
    np.divide(dist, trunc, out=dist)
    np.multiply(dist, _QMAX, out=dist)
    np.round(dist, out=dist)
    grid = dist.astype(np.uint8)
    return DistanceField(grid, origin, h, trunc, mesh_sha256, name)


# ---------------------------------------------------------------------------------------------------
# Disk cache


def field_cache_dir(cache: Path | None = None) -> Path:
    """Folder of cached fields (``cache`` overrides ``paths.cache_dir() / 'distance_fields'``)."""
    path = Path(cache) if cache is not None else paths.cache_dir() / CACHE_SUBDIR
    path.mkdir(parents=True, exist_ok=True)
    return path


def field_cache_path(name: str, mesh_sha256: str, params: DistanceFieldParams, cache: Path | None = None) -> Path:
    """Where the grid of ``name`` with that mesh hash and those parameters is stored (``.npy``).

    Its header (origin, cell size, truncation, hashes) is the ``.json`` file of the same stem.
    """
    return field_cache_dir(cache) / f"{name}-{mesh_sha256[:16]}-{params.key()}.npy"


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_field(field: DistanceField, path: Path) -> None:
    """Write a field as ``path`` (the grid, ``.npy``) and its ``.json`` header, each atomically.

    The header is written last: a reader that finds it finds a complete grid.
    """
    path = Path(path)
    header = {
        "format": FIELD_FORMAT_VERSION, "name": field.name, "mesh_sha256": field.mesh_sha256,
        "cell_size": field.cell_size, "truncation": field.truncation,
        "origin": [float(v) for v in field.origin], "shape": list(field.shape),
    }
    # A plain .npy, uncompressed: it can be memory-mapped, so loading every field is a copy at most.
    _atomic_write(path, lambda f: np.save(f, np.ascontiguousarray(field.grid, np.uint8)))
    _atomic_write(path.with_suffix(".json"), lambda f: f.write(json.dumps(header).encode()))


def load_field(path: Path, mmap: bool = False) -> DistanceField:
    """Read a field written by :func:`save_field` (``mmap``: the grid stays on disk, read lazily)."""
    path = Path(path)
    header = json.loads(path.with_suffix(".json").read_text())
    if header.get("format") != FIELD_FORMAT_VERSION:
        raise ValueError(f"{path}: field format {header.get('format')} != {FIELD_FORMAT_VERSION}")
    grid = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    if grid.dtype != np.uint8 or list(grid.shape) != list(header["shape"]):
        raise ValueError(f"{path}: grid {grid.dtype} {grid.shape} does not match its header")
    return DistanceField(
        grid, np.asarray(header["origin"], float), float(header["cell_size"]), float(header["truncation"]),
        str(header["mesh_sha256"]), str(header["name"]),
    )


def load_or_build_field(
    name: str, mesh_path: Path, params: DistanceFieldParams = DistanceFieldParams(), *,
    cache: Path | None = None, mesh_loader=None, mmap: bool = False, mesh_sha256: str | None = None,
) -> tuple[DistanceField, bool]:
    """The cached field of a mesh file, built and cached if missing or stale.

    Parameters
    ----------
    name : model name (part of the cache file name).
    mesh_path : the mesh file; its SHA-256 keys the cache.
    params : field parameters (their hash keys the cache).
    cache : cache folder (default ``paths.cache_dir() / 'distance_fields'``).
    mesh_loader : callable returning the trimesh (default: ``trimesh.load(mesh_path)``).
    mmap : return a memory-mapped grid when the field is read from the cache.
    mesh_sha256 : the mesh file's hash if already known (saves reading the file again).

    Returns
    -------
    (field, built): ``built`` is True when the field had to be computed.
    """
    sha = mesh_sha256 or mesh_file_sha256(mesh_path)
    path = field_cache_path(name, sha, params, cache)
    if path.is_file() and path.with_suffix(".json").is_file():
        try:
            return load_field(path, mmap), False
        except (OSError, ValueError, KeyError, TypeError):
            pass  # corrupt or from another version: rebuild below
    mesh = mesh_loader() if mesh_loader is not None else trimesh.load(mesh_path, force="mesh", process=False)
    field = build_distance_field(mesh, params, name=name, mesh_sha256=sha)
    save_field(field, path)
    # Fields of the same model from older meshes or parameters are removed to keep the cache small
    # (model names have no '-', so "<name>-*" matches this model only).
    for old in path.parent.glob(f"{name}-*"):
        if old.stem != path.stem and old.stem.count("-") == path.stem.count("-") and old.suffix in (".npy", ".json", ".npz"):
            old.unlink(missing_ok=True)
    return field, True


# ---------------------------------------------------------------------------------------------------
# Packed bank for vectorised lookups


@dc.dataclass(frozen=True, eq=False)
class FieldBank:
    """Many distance fields packed into one flat ``uint8`` array.

    Attributes
    ----------
    names : (F,) model names, in bank order.
    data : (sum of cells,) all grids, C order, concatenated.
    offsets : (F,) start of each grid in ``data``.
    shapes : (F, 3) grid shapes.
    origins : (F, 3) cell (0, 0, 0) centres in each model's frame O (m).
    cell_size, truncation : shared by every field (m).
    """

    names: tuple[str, ...]
    data: np.ndarray
    offsets: np.ndarray
    shapes: np.ndarray
    origins: np.ndarray
    cell_size: float
    truncation: float

    @classmethod
    def from_fields(cls, fields: Sequence[DistanceField]) -> "FieldBank":
        """Pack fields (copied into one array; a single in-memory field is used in place)."""
        if not fields:
            raise ValueError("no distance fields to pack")
        if len(fields) == 1 and isinstance(fields[0].grid, np.ndarray) and not isinstance(fields[0].grid, np.memmap) \
                and fields[0].grid.flags.c_contiguous:
            f = fields[0]
            return cls((f.name,), f.grid.reshape(-1), np.zeros(1, np.int64), np.array([f.shape], np.int64),
                       np.array([f.origin], float), float(f.cell_size), float(f.truncation))
        h, trunc = fields[0].cell_size, fields[0].truncation
        for f in fields:
            if f.cell_size != h or f.truncation != trunc:
                raise ValueError("fields in one bank must share cell size and truncation")
        sizes = np.array([f.grid.size for f in fields], np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        data = np.empty(int(sizes.sum()), np.uint8)
        for f, o, s in zip(fields, offsets, sizes):
            data[o:o + s] = f.grid.ravel()
        return cls(
            tuple(f.name for f in fields), data, offsets,
            np.array([f.shape for f in fields], np.int64), np.array([f.origin for f in fields], float),
            float(h), float(trunc),
        )

    @property
    def nbytes(self) -> int:
        """Memory held by the bank's arrays."""
        return int(self.data.nbytes + self.offsets.nbytes + self.shapes.nbytes + self.origins.nbytes)

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def field(self, name: str) -> DistanceField:
        """One field back out of the bank (a view, no copy)."""
        i = self.index(name)
        n = int(np.prod(self.shapes[i]))
        grid = self.data[self.offsets[i]:self.offsets[i] + n].reshape(self.shapes[i])
        return DistanceField(grid, self.origins[i].copy(), self.cell_size, self.truncation, "", name)

    def lookup(self, field_ids: np.ndarray, p_OQ: np.ndarray, gradient: bool = False):
        """Trilinear truncated distance (and gradient) of points, each in its own field.

        Parameters
        ----------
        field_ids : (H,) field index per group of points (or a scalar).
        p_OQ : (H, M, 3) points, group h in the frame O of field ``field_ids[h]`` (m); or (N, 3)
            points with (N,) ``field_ids`` (one field per point).
        gradient : also return the gradient of the interpolant.

        Returns
        -------
        d : (H, M) (or (N,)) distances in metres; ``truncation`` outside the grid.
        g : (H, M, 3) (or (N, 3)) gradients in frame O (zero outside the grid); None unless
            ``gradient``.
        """
        p = np.asarray(p_OQ)
        flat = p.ndim == 2
        if flat:  # one field per point: groups of one point
            p = p[:, None, :]
        fid = np.broadcast_to(np.asarray(field_ids, np.intp), p.shape[:1])
        d, g = self.lookup_xyz(fid, p[..., 0], p[..., 1], p[..., 2], gradient)
        if flat:
            d = d[:, 0]
            g = None if g is None else g[:, 0]
        return d, g

    def lookup_xyz(self, fid: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, gradient: bool = False):
        """:meth:`lookup` with the coordinates as separate (H, M) arrays (the fitter's fast path).

        Parameters
        ----------
        fid : (H,) field index per group (row).
        x, y, z : (H, M) coordinates in the frames O of the rows' fields (m).
        gradient : also return the gradient.

        Returns
        -------
        d : (H, M) distances (m); g : (H, M, 3) gradients or None.
        """
        # Per-row constants broadcast over the row's points (cheaper than per-point gathers), float32
        # arithmetic (0.1 um resolution over a 1 m grid is plenty), and no reductions over small axes.
        f = np.float32
        inv_h = f(1.0 / self.cell_size)
        shapes = self.shapes[fid]
        origins = self.origins[fid].astype(f)
        ux = (np.asarray(x, f) - origins[:, 0:1]) * inv_h
        uy = (np.asarray(y, f) - origins[:, 1:2]) * inv_h
        uz = (np.asarray(z, f) - origins[:, 2:3]) * inv_h
        fx, fy, fz = np.floor(ux), np.floor(uy), np.floor(uz)
        tx, ty, tz = ux - fx, uy - fy, uz - fz
        ix, iy, iz = fx.astype(np.intp), fy.astype(np.intp), fz.astype(np.intp)
        inside = (ix >= 0) & (iy >= 0) & (iz >= 0)
        inside &= ix <= (shapes[:, 0:1] - 2)
        inside &= iy <= (shapes[:, 1:2] - 2)
        inside &= iz <= (shapes[:, 2:3] - 2)
        sz = shapes[:, 2:3]
        sy = shapes[:, 1:2] * sz
        base = self.offsets[fid][:, None] + ix * sy + iy * sz + iz
        outside = ~inside
        base[outside] = 0  # any valid index: the value is replaced below
        data = self.data
        c000 = data[base].astype(f)
        c001 = data[base + 1].astype(f)
        c010 = data[base + sz].astype(f)
        c011 = data[base + (sz + 1)].astype(f)
        c100 = data[base + sy].astype(f)
        c101 = data[base + (sy + 1)].astype(f)
        c110 = data[base + (sy + sz)].astype(f)
        c111 = data[base + (sy + sz + 1)].astype(f)
        e00 = c001 - c000  # differences along z of the four z-edges of the cell
        e01 = c011 - c010
        e10 = c101 - c100
        e11 = c111 - c110
        c00 = c000 + e00 * tz
        c01 = c010 + e01 * tz
        c10 = c100 + e10 * tz
        c11 = c110 + e11 * tz
        c0 = c00 + (c01 - c00) * ty
        c1 = c10 + (c11 - c10) * ty
        q = c0 + (c1 - c0) * tx
        scale = self.truncation / _QMAX
        d = q.astype(np.float64) * scale
        d[outside] = self.truncation
        if not gradient:
            return d, None
        g = np.empty(d.shape + (3,))
        g[..., 0] = c1 - c0
        g[..., 1] = (c01 - c00) + ((c11 - c10) - (c01 - c00)) * tx
        ez0 = e00 + (e01 - e00) * ty
        ez1 = e10 + (e11 - e10) * ty
        g[..., 2] = ez0 + (ez1 - ez0) * tx
        g *= scale / self.cell_size
        g[outside] = 0.0
        return d, g

    def nearest_xyz(self, fid: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Distance at the nearest cell centre: a quarter of the trilinear cost, for coarse searches.

        Same arguments as :meth:`lookup_xyz`; returns (H, M) distances (m), off by at most about
        0.9 cell sizes from the trilinear value.
        """
        f = np.float32
        inv_h = f(1.0 / self.cell_size)
        shapes = self.shapes[fid]
        origins = self.origins[fid].astype(f)
        ix = np.rint((np.asarray(x, f) - origins[:, 0:1]) * inv_h).astype(np.intp)
        iy = np.rint((np.asarray(y, f) - origins[:, 1:2]) * inv_h).astype(np.intp)
        iz = np.rint((np.asarray(z, f) - origins[:, 2:3]) * inv_h).astype(np.intp)
        inside = (ix >= 0) & (iy >= 0) & (iz >= 0)
        inside &= ix < shapes[:, 0:1]
        inside &= iy < shapes[:, 1:2]
        inside &= iz < shapes[:, 2:3]
        sz = shapes[:, 2:3]
        base = self.offsets[fid][:, None] + (ix * shapes[:, 1:2] + iy) * sz + iz
        outside = ~inside
        base[outside] = 0
        d = self.data[base] * (self.truncation / _QMAX)
        d[outside] = self.truncation
        return d

    def subset(self, keep: Iterable[str]) -> "FieldBank":
        """A bank of only the named fields (shares nothing; used rarely, e.g. by tests)."""
        fields = [self.field(n) for n in keep]
        return FieldBank.from_fields(fields)


def load_bank(
    models: Mapping[str, "object"], params: DistanceFieldParams = DistanceFieldParams(), *,
    cache: Path | None = None, progress: bool = False,
) -> tuple[FieldBank, list[str]]:
    """Load (building where needed) the fields of database models and pack them.

    Cached grids are memory-mapped and copied straight into the bank, so the peak memory of loading
    is the bank itself (one byte per cell), not twice that. A build started earlier in the background
    (:func:`start_field_build`) into the same cache is waited for first, whole, even if ``models`` names
    only some of its fields; if one of its workers failed, what it left is built here, not by new
    workers.

    Parameters
    ----------
    models : name -> ObjectModel (anything with ``mesh_path`` and ``load_mesh()``).
    params : field parameters.
    cache : cache folder override.
    progress : show a tqdm bar when some fields have to be built (~0.2-1.5 s per model).

    Returns
    -------
    (bank, built): the bank in sorted-name order and the names whose field was (re)built.
    """
    from tqdm import tqdm

    names = sorted(models)
    if not names:
        raise ValueError("no models to load distance fields for")
    fields, built = [], []
    key = _build_key(params, cache)
    pending = _PENDING.get(key)
    failed = False
    if pending is not None:  # a background build of this cache: its fields are ready when it ends
        built += sorted(set(pending.wait(progress)) & set(names))
        _PENDING.pop(key, None)  # after the wait: an interrupted one stays known
        failed = pending.failed
    # The bar is only worth showing when fields have to be built (loading takes a fraction of a second).
    shas = {n: mesh_file_sha256(models[n].mesh_path) for n in names}
    missing = _missing(names, shas, params, cache)
    workers = _build_workers(len(missing))
    if workers > 1 and not failed:  # a first run: the missing fields are built side by side, then loaded below
        # (after a failed build of workers, what it left is built here: its error would only repeat)
        build = _started_build({n: models[n] for n in missing}, shas, params, cache, workers)
        if build is not None:
            built += sorted(build.wait(progress))
    left = [n for n in missing if n not in built]
    for name in tqdm(names, desc="building distance fields", disable=not (progress and left)):
        m = models[name]
        field, was_built = load_or_build_field(
            name, m.mesh_path, params, cache=cache, mesh_loader=m.load_mesh, mmap=True, mesh_sha256=shas[name]
        )
        fields.append(dc.replace(field, name=name))
        if was_built and name not in built:
            built.append(name)
    return FieldBank.from_fields(fields), built


def _missing(names, shas: Mapping[str, str], params: DistanceFieldParams, cache: Path | None) -> list[str]:
    """The names whose field is not in the cache."""
    return [n for n in names if not field_cache_path(n, shas[n], params, cache).with_suffix(".json").is_file()]


def _build_key(params: DistanceFieldParams, cache: Path | None) -> tuple[str, str]:
    return str(field_cache_dir(cache).resolve()), params.key()


#: Background builds by (cache folder, parameter key): started by :func:`start_field_build`, waited
#: for by the next :func:`load_bank` of that cache.
_PENDING: dict[tuple[str, str], "FieldBuild"] = {}


def start_field_build(
    models: Mapping[str, "object"], params: DistanceFieldParams = DistanceFieldParams(), *,
    cache: Path | None = None,
) -> "FieldBuild | None":
    """Start building the missing fields of ``models`` in worker processes and return at once.

    The next :func:`load_bank` of the same cache and parameters waits for these workers and then loads
    their fields, so the caller can do other work (build a station, let the objects settle) meanwhile.
    Returns None when nothing is started: every field is cached, a build of this cache was started and
    not yet collected by :func:`load_bank`, fewer than 4 are missing or only one process would build them
    (one CPU, ``DRAKE_GRASP_FIELD_WORKERS=1``), fewer than 2 can be built by a worker, or the processes
    cannot be started (a warning says why); :func:`load_bank` then builds the fields in its own process.
    """
    key = _build_key(params, cache)
    if key in _PENDING:
        return None
    names = sorted(models)
    shas = {n: mesh_file_sha256(models[n].mesh_path) for n in names}
    missing = _missing(names, shas, params, cache)
    workers = _build_workers(len(missing))
    if workers <= 1:
        return None
    build = _started_build({n: models[n] for n in missing}, shas, params, cache, workers)
    if build is None or not build.jobs:
        return None
    _PENDING[key] = build
    return build


def _started_build(models, shas, params, cache, workers) -> "FieldBuild | None":
    """A :class:`FieldBuild`, or None (with a warning) when its processes cannot be started: the fields
    are then built in the caller's process."""
    import warnings

    try:
        return FieldBuild(models, shas, params, cache, workers)
    except OSError as e:
        warnings.warn(f"could not start distance-field workers ({e}); the fields are built in this process",
                      RuntimeWarning, stacklevel=3)
        return None


def start_database_build(params: DistanceFieldParams = DistanceFieldParams()) -> "FieldBuild | None":
    """:func:`start_field_build` for the models the recognizer's default database holds (the built-in
    database and the user's models, into the default cache)."""
    from drake_grasp.objects.models import load_database

    return start_field_build(load_database(paths.objects_dir().resolve(), include_user=True), params)


def _build_workers(n_missing: int) -> int:
    """Processes that build ``n_missing`` fields: ``$DRAKE_GRASP_FIELD_WORKERS``, else one per CPU this
    process may use; 1 (in this process) for fewer than 4 fields, where starting processes costs more."""
    if n_missing < 4:
        return 1
    env = os.environ.get("DRAKE_GRASP_FIELD_WORKERS")
    if env:
        return max(1, min(int(env), n_missing))
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, n_missing))


def _worker_mesh_path(model) -> str | None:
    """The mesh file of ``model`` if a worker process loads it exactly as ``model.load_mesh()`` does
    (a database or user :class:`~drake_grasp.objects.models.ObjectModel`), else None."""
    from drake_grasp.objects.models import ObjectModel

    return str(model.mesh_path) if type(model).load_mesh is ObjectModel.load_mesh else None


class FieldBuild:
    """Fields being built in ``workers`` processes, started by the constructor; :meth:`wait` joins them.

    Each worker is ``python -P -m drake_grasp.recognition.distance_field`` (a fresh interpreter: unlike
    multiprocessing's spawn it never re-runs the caller's main script, and unlike fork it inherits no
    threads). It is handed one field at a time from a shared queue, largest meshes first, so the
    workers finish together, and builds it with :func:`load_or_build_field` (same grids, atomic cache
    writes). Models whose mesh a worker cannot load the same way, and any field a failed worker left
    out, are built afterwards in the caller's process by :func:`load_bank` (which then starts no other
    workers: ``failed``). A worker's failure is reported with the field it was building; an interrupted
    :meth:`wait` stops the workers.
    """

    def __init__(self, models: Mapping[str, "object"], shas: Mapping[str, str], params: DistanceFieldParams,
                 cache: Path | None, workers: int):
        import subprocess
        import sys
        import threading

        import drake_grasp

        jobs = [(n, _worker_mesh_path(models[n]), shas[n]) for n in models]
        self.jobs = sorted((j for j in jobs if j[1] is not None), key=lambda j: -Path(j[1]).stat().st_size)
        self.built: list[str] = []
        #: Whether a worker failed (load_bank then builds what is left in its own process).
        self.failed = False
        self._queue = list(reversed(self.jobs))  # popped from the end: largest first
        self._names = {j[0] for j in self.jobs}
        self._lock = threading.Condition()
        self._errors: list[tuple[int, str, str]] = []
        self._current: dict[int, str] = {}  # worker pid -> the field it was handed last
        self._finished = 0
        self._procs, self._readers = [], []
        if len(self.jobs) < 2:  # not worth a process: load_bank builds it in-process
            self.jobs = []
            return
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        root = str(Path(drake_grasp.__file__).resolve().parent.parent)  # this drake_grasp, not another
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        header = json.dumps({"params": dc.asdict(params), "cache": None if cache is None else str(cache)})
        try:
            for _ in range(min(workers, len(self.jobs))):
                err = tempfile.TemporaryFile("w+")  # a file, not a pipe: a chatty worker never blocks on it
                # -P: no current folder first on sys.path, so the worker runs this drake_grasp (``root``) even
                # when started from inside another checkout.
                proc = subprocess.Popen([sys.executable, "-P", "-m", "drake_grasp.recognition.distance_field"],
                                        env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, text=True,
                                        bufsize=1)
                proc.err_file = err
                self._procs.append(proc)
                try:
                    proc.stdin.write(header + "\n")
                except (BrokenPipeError, OSError, ValueError):
                    pass  # the worker died at once: its reader reports it
                else:
                    self._feed(proc)
                reader = threading.Thread(target=self._follow, args=(proc,), daemon=True)
                reader.start()
                self._readers.append(reader)
        except BaseException:
            self.stop()
            raise

    def _feed(self, proc) -> None:
        """Hand ``proc`` the next field, or close its input when none is left."""
        with self._lock:
            job = self._queue.pop() if self._queue else None
            self._current[proc.pid] = job[0] if job is not None else ""
        try:
            if job is None:
                proc.stdin.close()
            else:
                proc.stdin.write(json.dumps(job) + "\n")
                proc.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):  # the worker died: wait() reports it
            if job is not None:
                with self._lock:
                    self._queue.append(job)

    def _follow(self, proc) -> None:
        for line in proc.stdout:
            name = line.strip()
            if name not in self._names:  # not a protocol line (a library printing): no field finished
                continue
            with self._lock:
                self.built.append(name)
                self._lock.notify_all()
            self._feed(proc)
        proc.wait()
        proc.err_file.seek(0)
        err = proc.err_file.read()
        proc.err_file.close()
        with self._lock:
            if proc.returncode != 0:
                self._errors.append((proc.returncode, self._current.get(proc.pid, ""), err))
                self.failed = True
            self._finished += 1
            self._lock.notify_all()

    def stop(self) -> None:
        """Stop every worker now (what they finished stays cached)."""
        with self._lock:
            self._queue.clear()
        for proc in self._procs:
            if proc.poll() is None:
                proc.kill()

    def wait(self, progress: bool = False) -> list[str]:
        """Block until every worker has finished; returns the names built (a bar with ``progress``)."""
        import warnings

        from tqdm import tqdm

        try:
            with tqdm(total=len(self.jobs), initial=len(self.built), disable=not (progress and self.jobs),
                      desc=f"building distance fields ({len(self._procs)} processes)") as bar:
                with self._lock:
                    while self._finished < len(self._procs):
                        self._lock.wait(0.5)
                        bar.update(len(self.built) - bar.n)
                    bar.update(len(self.built) - bar.n)
            for r in self._readers:
                r.join()
        except BaseException:  # interrupted: no worker outlives the wait
            self.stop()
            raise
        for code, name, err in self._errors:
            doing = f" while building the field of {name!r}" if name else ""
            detail = err.strip()[-500:] or "no message (killed by a signal, or out of memory?)"
            warnings.warn(f"a distance-field worker failed (exit {code}){doing}; the fields it left are "
                          f"built in this process: {detail}", RuntimeWarning, stacklevel=3)
        self._errors = []
        return list(self.built)


def _worker_main(stream_in, stream_out) -> None:
    """Worker of :class:`FieldBuild`: a JSON header line (the parameters and the cache), then one JSON
    ``[name, mesh path, mesh sha256]`` line per field to build; prints each name to ``stream_out`` when
    its field is cached."""
    job = json.loads(stream_in.readline())
    params = DistanceFieldParams(**job["params"])
    cache = Path(job["cache"]) if job["cache"] is not None else None
    for line in stream_in:
        if not line.strip():
            continue
        name, mesh_path, sha = json.loads(line)
        # As ObjectModel.load_mesh (the vertices and faces as stored).
        loader = lambda p=mesh_path: trimesh.load(p, file_type="obj", force="mesh", process=False)  # noqa: E731
        load_or_build_field(name, Path(mesh_path), params, cache=cache, mesh_loader=loader, mesh_sha256=sha)
        print(name, file=stream_out, flush=True)


if __name__ == "__main__":
    import sys

    _worker_main(sys.stdin, sys.stdout)
