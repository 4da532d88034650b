"""Where the model database and calibration data live, in a checkout and in an installed wheel."""

from __future__ import annotations

import functools
import os
from pathlib import Path

_PACKAGE_DIR = Path(__file__).resolve().parent


def models_dir() -> Path:
    """Root of the model database (robot and object models, grasp database, calibration).

    Looks, in order, at ``$DRAKE_GRASP_MODELS``, the ``models/`` folder of a source checkout
    (beside the package), and ``drake_grasp/models`` inside an installed wheel.

    Raises
    ------
    FileNotFoundError
        If none of these exists.
    """
    candidates = []
    if os.environ.get("DRAKE_GRASP_MODELS"):
        candidates.append(Path(os.environ["DRAKE_GRASP_MODELS"]))
    candidates += [_PACKAGE_DIR.parent / "models", _PACKAGE_DIR / "models"]
    for path in candidates:
        if (path / "objects").is_dir():
            return path
    raise FileNotFoundError(
        "drake_grasp model database not found; looked in "
        + ", ".join(str(p) for p in candidates)
        + ". Set DRAKE_GRASP_MODELS or regenerate with `drake-grasp models --regenerate`."
    )


def objects_dir() -> Path:
    """Folder of the household object models (one sub-folder per model)."""
    return models_dir() / "objects"


def cache_dir() -> Path:
    """Writable cache (distance fields and other derived data); ``$DRAKE_GRASP_CACHE`` overrides."""
    path = Path(os.environ.get("DRAKE_GRASP_CACHE", Path.home() / ".cache" / "drake_grasp"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def user_models_dir() -> Path:
    """Root of the user's own object models (issue 16): ``$DRAKE_GRASP_USER_MODELS``, by default a per-user
    data folder (``platformdirs.user_data_dir("drake_grasp")/models``, e.g. ``~/.local/share/drake_grasp/models``).

    It mirrors :func:`models_dir`: ``objects/<name>/`` (mesh, SDF, meta.json) and ``database/`` (offline
    grasps); see :mod:`drake_grasp.objects.user_models`. Not created here.
    """
    if os.environ.get("DRAKE_GRASP_USER_MODELS"):
        return Path(os.environ["DRAKE_GRASP_USER_MODELS"]).expanduser()
    return _user_data_dir(os.environ.get("HOME"), os.environ.get("XDG_DATA_HOME")) / "models"


@functools.lru_cache(maxsize=4)
def _user_data_dir(home: str | None, xdg_data_home: str | None) -> Path:
    """The per-user data folder of drake_grasp (cached: it is looked up on every model lookup)."""
    try:
        import platformdirs
    except ImportError:  # not a dependency: the XDG default it would give on Linux
        return Path(xdg_data_home or Path.home() / ".local" / "share") / "drake_grasp"
    return Path(platformdirs.user_data_dir("drake_grasp", appauthor=False))
