"""Reading a user's point cloud (PLY or PCD, world frame, metres, z up) with Open3D."""

from __future__ import annotations

from pathlib import Path

import numpy as np

CLOUD_SUFFIXES = (".ply", ".pcd")


def read_cloud(path) -> np.ndarray:
    """(N, 3) finite points of a PLY or PCD file.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        Not a .ply/.pcd file, or no finite point could be read from it.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"cloud file not found: {path}")
    if path.suffix.lower() not in CLOUD_SUFFIXES:
        raise ValueError(f"{path}: expected a .ply or .pcd point cloud")
    points = np.asarray(o3d.io.read_point_cloud(str(path)).points, float).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) == 0:
        raise ValueError(f"{path}: no points read (empty or unreadable cloud)")
    return points
