"""`pip install .` must ship every module and the model database inside the wheel."""

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for p in (ROOT / "drake_grasp").rglob("__init__.py")
    }
    assert found <= listed, f"add {sorted(found - listed)} to [tool.setuptools] packages"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
         "-q", "-w", str(out)],
        check=True, capture_output=True, cwd=out,
    )
    (path,) = out.glob("drake_grasp-*.whl")
    with zipfile.ZipFile(path) as z:
        return set(z.namelist())


def test_wheel_has_all_modules(wheel):
    modules = {str(p.relative_to(ROOT)) for p in (ROOT / "drake_grasp").rglob("*.py")}
    assert modules <= wheel, sorted(modules - wheel)


def test_wheel_has_the_model_database(wheel):
    committed = subprocess.run(
        ["git", "ls-files", "models"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    if not committed:  # not a git checkout: compare against the folder
        committed = [str(p.relative_to(ROOT)) for p in (ROOT / "models").rglob("*") if p.is_file()]
    # Dot files (.gitignore) are repository housekeeping, not model data.
    expected = {"drake_grasp/" + f for f in committed if not f.rsplit("/", 1)[-1].startswith(".")}
    assert "drake_grasp/models/objects/manifest.json" in expected
    assert expected <= wheel, sorted(expected - wheel)[:10]
