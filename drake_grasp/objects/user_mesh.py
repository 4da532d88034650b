"""Bring your own object: turn any mesh file into a database-style object model.

:func:`prepare_user_mesh` loads an OBJ, STL, PLY, OFF or glTF/GLB file (via trimesh; metres, z up unless
told otherwise), validates it, moves it into the object-frame convention (footprint centred on
x = y = 0, lowest point at z = 0), repairs it if it is not a closed surface (merge vertices, fix winding
and normals, fill holes; as a last resort its convex hull), and writes ``<name>.obj``, ``<name>.sdf``
and ``meta.json`` exactly as for database models. Every problem surfaces either as a
:class:`MeshLoadError` that says what is wrong with the file, or as a :class:`UserMeshWarning` that
says what was done to it.
"""

from __future__ import annotations

import hashlib
import math
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from drake_grasp import paths
from drake_grasp.objects.models import ObjectModel, horizontal_widths, write_model

#: File types accepted (trimesh loaders).
SUPPORTED_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
#: Largest and smallest accepted extents (m).
MAX_SIZE = 2.0
MIN_SIZE = 0.005
#: Above this extent (m) the mesh is accepted with a warning (larger than a household object).
LARGE_SIZE = 0.5
#: Default effective density (kg/m^3) of a user object treated as a solid.
DEFAULT_DENSITY = 500.0
#: With the default density, the mass is capped here (kg); the PR2 arm's payload is 1.8 kg.
DEFAULT_MAX_MASS = 1.0
PAYLOAD = 1.8
USER_CLASS = "user"
_UP_AXES = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),  # y up -> z up
    "x": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),  # x up -> z up
}


class MeshLoadError(ValueError):
    """The file cannot be turned into an object model (unreadable, empty, non-finite, absurd size)."""


class UserMeshWarning(UserWarning):
    """Something was changed or is questionable about a user mesh (repair, hull, size, mass)."""


def _warn(message: str) -> None:
    warnings.warn(message, UserMeshWarning, stacklevel=3)


def sanitize_name(text: str) -> str:
    """A model name from arbitrary text: letters, digits, '_' and '-' only."""
    name = re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")
    if not name:
        name = "user_mesh"
    if not name[0].isalpha():
        name = "m_" + name
    return name


def load_user_mesh(path: Path | str) -> trimesh.Trimesh:
    """Read a mesh file into one triangle mesh (scenes are concatenated), or raise :class:`MeshLoadError`."""
    path = Path(path)
    if not path.exists():
        raise MeshLoadError(f"{path}: no such file")
    if not path.is_file():
        raise MeshLoadError(f"{path}: not a regular file")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshLoadError(f"{path}: unsupported file type {suffix or '(none)'}; use one of {', '.join(SUPPORTED_SUFFIXES)}")
    if path.stat().st_size == 0:
        raise MeshLoadError(f"{path}: the file is empty")
    try:
        loaded = trimesh.load(path, file_type=suffix[1:], force="mesh", process=False)
    except Exception as exc:  # trimesh raises many different types for garbage input
        raise MeshLoadError(f"{path}: cannot read as a {suffix[1:].upper()} mesh ({type(exc).__name__}: {exc})") from exc
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        loaded = trimesh.util.concatenate(geoms) if geoms else None
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshLoadError(f"{path}: contains no triangle mesh (got {type(loaded).__name__}; a point cloud?)")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces)
    if len(vertices) == 0 or len(faces) == 0:
        raise MeshLoadError(
            f"{path}: no triangles could be read ({len(vertices)} vertices, {len(faces)} faces); "
            f"is it a valid {suffix[1:].upper()} mesh file?"
        )
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(vertices), axis=1)))
        raise MeshLoadError(f"{path}: {bad} of {len(vertices)} vertices have NaN or infinite coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshLoadError(f"{path}: faces reference vertices that do not exist")
    return trimesh.Trimesh(vertices, faces.astype(np.int64), process=False)


def _clean(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh = mesh.copy()
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    return mesh


def _is_closed(mesh: trimesh.Trimesh) -> bool:
    return bool(len(mesh.faces) > 0 and mesh.is_watertight and mesh.is_winding_consistent)


def _open3d_mesh(mesh: trimesh.Trimesh):
    import open3d as o3d

    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)),
    )


def _from_open3d(o3d_mesh) -> trimesh.Trimesh:
    vertices = np.array(o3d_mesh.vertices, dtype=np.float64, copy=True)
    faces = np.array(o3d_mesh.triangles, dtype=np.int64, copy=True)
    return trimesh.Trimesh(vertices, faces, process=True)


def _fix_winding(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Consistent, outward winding (trimesh.repair; open3d if trimesh lacks its networkx dependency)."""
    try:
        trimesh.repair.fix_normals(mesh)
        return mesh
    except ImportError:
        pass
    o3d_mesh = _open3d_mesh(mesh)
    o3d_mesh.orient_triangles()
    out = _from_open3d(o3d_mesh)
    trimesh.repair.fix_inversion(out)
    return out


def _fill_holes(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Fill boundary holes: trimesh.repair first (it closes holes of three or four edges), then Open3D's
    hole filling for what is still open (a scan's larger holes), or when trimesh lacks networkx."""
    try:
        trimesh.repair.fill_holes(mesh)
        if mesh.is_watertight:
            return mesh
    except ImportError:
        pass
    import open3d as o3d

    legacy = _open3d_mesh(mesh)
    tensor_mesh = o3d.t.geometry.TriangleMesh.from_legacy(legacy)
    filled = tensor_mesh.fill_holes(hole_size=1e6)
    # keep the tensors alive while copying: .numpy() is a view of their memory
    positions, indices = filled.vertex.positions, filled.triangle.indices
    vertices = np.array(positions.numpy(), dtype=np.float64, copy=True)
    faces = np.array(indices.numpy(), dtype=np.int64, copy=True)
    del positions, indices, filled, tensor_mesh, legacy
    return trimesh.Trimesh(vertices, faces, process=True)


def repair(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, list[str]]:
    """A closed, outward-wound version of ``mesh`` and the list of what was done to get it."""
    actions: list[str] = []
    work = _clean(mesh)
    if len(work.faces) == 0:
        raise MeshLoadError("all triangles are degenerate")
    centred = np.asarray(work.vertices) - np.asarray(work.vertices).mean(axis=0)
    thickness = np.linalg.svd(centred, compute_uv=False)[-1] / math.sqrt(len(centred))
    if len(work.vertices) < 4 or thickness < 1e-6:
        raise MeshLoadError("the mesh is flat (all vertices in one plane) and encloses no volume")
    if len(work.faces) != len(mesh.faces) or len(work.vertices) != len(mesh.vertices):
        actions.append(
            f"merged duplicate vertices and dropped degenerate/duplicate faces "
            f"({len(mesh.vertices)}->{len(work.vertices)} vertices, {len(mesh.faces)}->{len(work.faces)} faces)"
        )
    if not _is_closed(work):
        try:
            if not work.is_winding_consistent:
                work = _fix_winding(work)
                actions.append("made the face winding consistent")
            if not work.is_watertight:
                n_before = len(work.faces)
                work = _fill_holes(work)
                work = _fix_winding(work)
                actions.append(f"filled holes ({len(work.faces) - n_before} faces added)")
        except MeshLoadError:
            raise
        except Exception as exc:  # a repair step failed; fall through to the convex hull
            actions.append(f"repair failed ({type(exc).__name__}: {exc})")
    if _is_closed(work) and work.volume < 0:
        work.invert()
        actions.append("inverted inward-facing normals")
    if not (_is_closed(work) and work.volume > 0):
        original_volume = abs(float(_clean(mesh).volume)) if len(mesh.faces) else 0.0
        try:
            hull = work.convex_hull if len(work.vertices) >= 4 else None
        except Exception as exc:
            raise MeshLoadError(f"cannot be repaired or approximated by a convex hull ({type(exc).__name__}: {exc})") from exc
        if hull is None or not hull.is_watertight or hull.volume <= 0:
            raise MeshLoadError("the mesh encloses no volume (flat or degenerate) and cannot be repaired")
        actions.append(
            f"still not watertight after repair: approximated by its convex hull "
            f"(hull volume {hull.volume * 1e6:.1f} cm^3, {len(hull.faces)} faces; "
            f"open-surface volume estimate {original_volume * 1e6:.1f} cm^3)"
        )
        work = hull
    return work, actions


def to_object_frame(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Translate so the footprint is centred on x = y = 0 and the lowest point is at z = 0.

    The footprint is the set of vertices within max(1 mm, 2 % of the height) of the lowest point; its
    centre is the centre of their bounding rectangle. Returns the moved mesh and the translation.
    """
    v = np.asarray(mesh.vertices)
    z0 = float(v[:, 2].min())
    height = float(v[:, 2].max()) - z0
    foot = v[v[:, 2] <= z0 + max(1e-3, 0.02 * height)]
    centre = 0.5 * (foot[:, :2].min(axis=0) + foot[:, :2].max(axis=0))
    shift = np.array([-centre[0], -centre[1], -z0])
    moved = mesh.copy()
    moved.apply_translation(shift)
    return moved, shift


def rotational_symmetry_error(mesh: trimesh.Trimesh, samples: int = 3000, seed: int = 0) -> float:
    """99th-percentile distance (m) between the surface rotated about z and the surface itself.

    Surface points are sampled (seeded), rotated about the z axis through the origin by several angles,
    and their distances to the unrotated surface measured; small for a rotationally symmetric mesh. The
    high percentile ignores a few noisy points of a scan but not a feature such as a mug's handle.
    """
    pts, _ = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    worst = 0.0
    for angle in (0.61, 1.93, 3.37):
        c, s = math.cos(angle), math.sin(angle)
        rot = pts @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
        _, dist, _ = trimesh.proximity.closest_point(mesh, rot)
        worst = max(worst, float(np.percentile(dist, 99)))
    return worst


def _cache_key(data: bytes, options: dict[str, Any]) -> str:
    h = hashlib.sha256(data)
    h.update(repr(sorted(options.items())).encode())
    return h.hexdigest()[:16]


def prepare_user_mesh(
    path: Path | str,
    name: str | None = None,
    out_dir: Path | str | None = None,
    *,
    scale: float = 1.0,
    up_axis: str = "z",
    density: float | None = None,
    symmetric: bool | None = None,
    object_class: str = USER_CLASS,
) -> ObjectModel:
    """Turn a user's mesh file into an object model folder and return its :class:`ObjectModel`.

    Parameters
    ----------
    path:
        OBJ, STL, PLY, OFF, glTF or GLB file, in metres (see ``scale``) with z up (see ``up_axis``).
    name:
        Model name; defaults to the file name's stem (sanitised).
    out_dir:
        Folder for ``<name>.obj``, ``<name>.sdf`` and ``meta.json``; defaults to
        ``paths.cache_dir()/"user_meshes"/<hash of the file and options>``.
    scale:
        Multiplies every coordinate (``0.001`` for a file in millimetres).
    up_axis:
        ``"z"`` (default), ``"y"`` (glTF's convention) or ``"x"``: the file's axis that points up.
    density:
        Effective density in kg/m^3. By default :data:`DEFAULT_DENSITY`, lowered (with a warning) if the
        mass would exceed :data:`DEFAULT_MAX_MASS`.
    symmetric:
        Whether the object is rotationally symmetric about its z axis; ``None`` detects it.

    Raises
    ------
    MeshLoadError
        Unreadable, empty, non-finite, degenerate or absurdly sized (> 2 m or < 5 mm) input.

    Warns
    -----
    UserMeshWarning
        When the mesh was repaired or replaced by its convex hull, is unusually large, or its mass was
        capped.
    """
    path = Path(path)
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    if up_axis not in _UP_AXES:
        raise ValueError(f"up_axis must be one of {sorted(_UP_AXES)}, got {up_axis!r}")
    if density is not None and not (math.isfinite(density) and density > 0):
        raise ValueError(f"density must be positive, got {density!r}")
    raw = load_user_mesh(path)
    vertices = np.asarray(raw.vertices) @ _UP_AXES[up_axis].T * float(scale)
    mesh = trimesh.Trimesh(vertices, raw.faces, process=False)

    extent = float(np.max(mesh.extents))
    if extent > MAX_SIZE:
        raise MeshLoadError(
            f"{path}: the mesh is {extent:.3g} m across, larger than {MAX_SIZE} m; "
            "coordinates must be in metres (for millimetres pass scale=0.001)"
        )
    if extent < MIN_SIZE:
        raise MeshLoadError(
            f"{path}: the mesh is only {extent * 1000:.3g} mm across, smaller than {MIN_SIZE * 1000:.0f} mm; "
            "coordinates must be in metres"
        )
    if extent > LARGE_SIZE:
        _warn(f"{path.name}: the mesh is {extent:.2f} m across, large for a household object on a table")

    try:
        mesh, actions = repair(mesh)
    except MeshLoadError as exc:
        raise MeshLoadError(f"{path}: {exc}") from None
    if any("convex hull" in a for a in actions):
        _warn(f"{path.name}: " + "; ".join(actions))
    elif any(not a.startswith("merged") for a in actions):
        _warn(f"{path.name}: repaired the mesh: " + "; ".join(actions))

    mesh, shift = to_object_frame(mesh)

    if symmetric is None:
        min_w, _ = horizontal_widths(mesh)
        tol = max(5e-4, 0.01 * float(np.max(mesh.extents[:2])))
        symmetric = bool(rotational_symmetry_error(mesh) < tol and min_w > 0)

    rho = DEFAULT_DENSITY if density is None else float(density)
    volume = float(mesh.volume)
    mass = rho * volume
    if density is None and mass > DEFAULT_MAX_MASS * (1 + 1e-6):
        rho = DEFAULT_MAX_MASS / volume
        _warn(
            f"{path.name}: at {DEFAULT_DENSITY:.0f} kg/m^3 the object would weigh {mass:.2f} kg; "
            f"density lowered to {rho:.0f} kg/m^3 so it weighs {DEFAULT_MAX_MASS} kg (pass density= to override)"
        )
    elif mass > PAYLOAD:
        _warn(f"{path.name}: the object weighs {mass:.2f} kg, more than the PR2 arm's {PAYLOAD} kg payload")

    data = path.read_bytes()
    model_name = sanitize_name(name if name is not None else path.stem)
    options = {"scale": float(scale), "up_axis": up_axis, "density": density, "symmetric": symmetric, "name": model_name}
    if out_dir is None:
        out_dir = paths.cache_dir() / "user_meshes" / _cache_key(data, options)
    out_dir = Path(out_dir)
    meta = write_model(
        out_dir,
        model_name,
        mesh,
        object_class,
        rho,
        symmetric,
        material="user mesh (effective density)",
        description=f"user mesh from {path.name}",
        generator={"module": "drake_grasp.objects.user_mesh", "function": "prepare_user_mesh", "parameters": options},
        extra={
            "source": {"file": path.name, "sha256": hashlib.sha256(data).hexdigest(), "format": path.suffix.lower()[1:]},
            "repairs": actions,
            "translation_to_object_frame": shift.tolist(),
        },
    )
    return ObjectModel.from_meta(meta, out_dir, test_set=False)
