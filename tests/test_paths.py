"""Model database lookup in a checkout, in an installed wheel, and by environment variable."""

import pytest

from drake_grasp import paths


def test_checkout_layout_is_found():
    assert (paths.models_dir() / "objects" / "manifest.json").is_file()


def test_installed_layout(tmp_path, monkeypatch):
    package = tmp_path / "site-packages" / "drake_grasp"
    (package / "models" / "objects").mkdir(parents=True)
    monkeypatch.setattr(paths, "_PACKAGE_DIR", package)
    monkeypatch.delenv("DRAKE_GRASP_MODELS", raising=False)
    assert paths.models_dir() == package / "models"


def test_environment_override(tmp_path, monkeypatch):
    (tmp_path / "objects").mkdir()
    monkeypatch.setenv("DRAKE_GRASP_MODELS", str(tmp_path))
    assert paths.models_dir() == tmp_path


def test_missing_database_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "_PACKAGE_DIR", tmp_path / "pkg")
    monkeypatch.delenv("DRAKE_GRASP_MODELS", raising=False)
    with pytest.raises(FileNotFoundError, match="model database not found"):
        paths.models_dir()


def test_cache_dir_override(tmp_path, monkeypatch):
    monkeypatch.setenv("DRAKE_GRASP_CACHE", str(tmp_path / "c"))
    assert paths.cache_dir() == tmp_path / "c" and (tmp_path / "c").is_dir()
