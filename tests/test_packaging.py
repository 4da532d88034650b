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


def test_wheel_has_the_scenario_files(wheel):
    shipped = {"drake_grasp/scenarios/" + p.name for p in (ROOT / "scenarios").glob("*.yaml")}
    assert "drake_grasp/scenarios/three_objects.yaml" in shipped
    assert shipped <= wheel, sorted(shipped - wheel)


def test_every_shipped_scenario_loads_and_is_valid():
    from drake_grasp.scenario import load_scenario

    for path in sorted((ROOT / "scenarios").glob("*.yaml")):
        scenario = load_scenario(path)
        assert scenario.objects, path.name


def test_the_clutter_scenario_keeps_objects_three_centimetres_apart():
    import itertools

    import numpy as np

    from drake_grasp.objects.models import get_model
    from drake_grasp.scenario import load_scenario

    scenario = load_scenario(ROOT / "scenarios" / "five_objects_clutter.yaml")
    assert len(scenario.objects) == 5
    # Each footprint's half diagonal bounds it whatever its yaw.
    radius = {o.model: float(np.hypot(*get_model(o.model).dimensions[:2])) / 2 for o in scenario.objects}
    for a, b in itertools.combinations(scenario.objects, 2):
        assert np.hypot(a.x - b.x, a.y - b.y) - radius[a.model] - radius[b.model] >= 0.03, (a.model, b.model)
