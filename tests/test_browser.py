"""Meshcat pages opened in a real browser (headless Chromium): the saved page and the live server page
show the robot, the table and the grasps, with the view aimed at the target object.

Each drawing is found by difference: the page is captured once as it is and once with that drawing
hidden, and the pixels that change must be many and where the drawing should be. Needs Chromium
(``./run.sh test`` installs Debian's package); without it these tests skip, unless
``DRAKE_GRASP_REQUIRE_BROWSER=1`` (set by CI) makes a missing browser a failure.
"""

import os

import numpy as np
import pytest

from drake_grasp.browser import (
    BrowserError,
    HeadlessChromium,
    changed_pixels,
    find_chromium,
)

pytestmark = pytest.mark.browser

WIDTH, HEIGHT = 800, 600
ROBOT, TABLE, GRASPS = "/drake/visualizer/pr2", "/drake/visualizer/table_visual", "/drake/grasps"


@pytest.fixture(scope="module")
def browser():
    if find_chromium() is None:
        if os.environ.get("DRAKE_GRASP_REQUIRE_BROWSER") == "1":
            pytest.fail("DRAKE_GRASP_REQUIRE_BROWSER=1 but no Chromium is installed")
        pytest.skip("no Chromium (install Debian's chromium package)")
    with HeadlessChromium(width=WIDTH, height=HEIGHT) as chromium:
        yield chromium


@pytest.fixture(scope="module")
def planned_meshcat():
    """A live Meshcat showing the station and one plan: the tall mug at (0.65, -0.05), cluster planner."""
    from pydrake.geometry import Meshcat

    from drake_grasp.scenario import ObjectPlacement, Scenario
    from drake_grasp.station import plan_scenario

    meshcat = Meshcat()
    report, _ = plan_scenario(Scenario(objects=[ObjectPlacement(model="mug_tall", x=0.65, y=-0.05, yaw=0.4)]),
                              planner="cluster", meshcat=meshcat)
    assert report.n_grasps > 0
    for path in (ROBOT, TABLE, GRASPS):
        assert meshcat.HasPath(path), path
    return meshcat


def _centroid(mask):
    rows, cols = np.nonzero(mask)
    return np.array([cols.mean() / mask.shape[1], rows.mean() / mask.shape[0]])  # (x, y) in [0, 1]


def _keep(name, full, masks):
    """With ``DRAKE_GRASP_BROWSER_CAPTURES=DIR``, save the capture and its difference masks there (the
    committed docs/browser_test/ pictures come from this)."""
    folder = os.environ.get("DRAKE_GRASP_BROWSER_CAPTURES")
    if not folder:
        return
    from pathlib import Path

    from PIL import Image

    Path(folder).mkdir(parents=True, exist_ok=True)
    Image.fromarray(full).save(Path(folder) / f"{name}.png", optimize=True)
    tinted = [np.where(m[..., None], full, (full * 0.25).astype(np.uint8)) for m in masks]
    Image.fromarray(np.hstack(tinted)).save(Path(folder) / f"{name}_robot_table_grasps.png", optimize=True)


def _check_drawings(full, without, name=None):
    """``without[name]``: the capture with that drawing hidden; each must have drawn pixels where expected."""
    area = full.shape[0] * full.shape[1]
    robot, table, grasps = (changed_pixels(full, without[k]) for k in ("robot", "table", "grasps"))
    if name:
        _keep(name, full, (robot, table, grasps))
    # The view is aimed at the target object, so its grasps are drawn around the middle of the image.
    assert grasps.sum() > 0.002 * area, grasps.sum()
    assert np.all(np.abs(_centroid(grasps) - 0.5) < 0.12), _centroid(grasps)
    # The table top (where the cloud does not cover it) spreads under and around the object.
    assert table.sum() > 0.03 * area, table.sum()
    x, y = _centroid(table)
    assert 0.3 < x < 0.7 and 0.5 < y < 0.85, (x, y)
    # The camera stands in front of the table to the robot's right, so the robot is left of the object.
    assert robot.sum() > 0.03 * area, robot.sum()
    assert _centroid(robot)[0] < 0.45, _centroid(robot)


def test_a_saved_page_shows_robot_table_and_grasps_aimed_at_the_object(browser, planned_meshcat, tmp_path):
    meshcat = planned_meshcat

    def capture(name, hidden=None):
        if hidden:
            meshcat.SetProperty(hidden, "visible", False)
        page = tmp_path / f"{name}.html"
        page.write_text(meshcat.StaticHtml())
        if hidden:
            meshcat.SetProperty(hidden, "visible", True)
        return browser.screenshot(page)

    full = capture("full")
    without = {"robot": capture("no_robot", ROBOT), "table": capture("no_table", TABLE),
               "grasps": capture("no_grasps", GRASPS)}
    _check_drawings(full, without, "saved_page")


def test_the_live_server_page_shows_the_same_scene(browser, planned_meshcat):
    meshcat = planned_meshcat
    full = browser.screenshot(meshcat.web_url())
    without = {}
    for name, path in (("robot", ROBOT), ("table", TABLE), ("grasps", GRASPS)):
        meshcat.SetProperty(path, "visible", False)
        try:
            without[name] = browser.screenshot(meshcat.web_url())
        finally:
            meshcat.SetProperty(path, "visible", True)
    _check_drawings(full, without, "live_page")


def test_a_blank_page_has_no_drawings(browser, tmp_path):
    """The checks can fail: an empty Meshcat page differs from itself nowhere."""
    from pydrake.geometry import Meshcat

    page = tmp_path / "empty.html"
    page.write_text(Meshcat().StaticHtml())
    a, b = (browser.screenshot(page) for _ in range(2))
    assert a.shape == (HEIGHT, WIDTH, 3)
    assert not changed_pixels(a, b).any()
    with pytest.raises(AssertionError):
        _check_drawings(a, {"robot": b, "table": b, "grasps": b})


def test_a_missing_page_is_a_clear_error(browser, tmp_path):
    with pytest.raises(FileNotFoundError, match="no page"):
        browser.screenshot(tmp_path / "missing.html")


def test_a_browser_that_does_not_start_is_a_clear_error():
    with pytest.raises(BrowserError, match="Chromium exited"):
        HeadlessChromium(executable="/bin/false").start()
    with pytest.raises(ValueError, match="at least 16"):
        HeadlessChromium(executable="/bin/false", width=8)
    with pytest.raises(ValueError, match="differ in size"):
        changed_pixels(np.zeros((2, 2, 3), np.uint8), np.zeros((3, 2, 3), np.uint8))


def test_a_url_that_is_no_file_is_opened_as_a_url(browser):
    image = browser.screenshot("data:text/html,<body style='background:rgb(255,0,0)'></body>", require_drawn=False)
    assert image.shape == (HEIGHT, WIDTH, 3) and np.all(image[HEIGHT // 2, WIDTH // 2] == [255, 0, 0])
