"""Write docs/meshcat_plan.png: the demo's table planned with the collaborative planner, as the saved
Meshcat page shows it in headless Chromium (the robot, the table, the head camera's cloud, the clusters
and the ranked grasps coloured by confidence, yellow high).

    python docs/make_screenshot.py [--width 1000 --height 700]

Needs Chromium (Debian's ``chromium`` package). The picture is for reading, not for comparing:
``tests/test_browser.py`` checks what such a page draws.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

DOCS = Path(__file__).resolve().parent


def main(argv=None) -> Path:
    from PIL import Image
    from pydrake.geometry import Meshcat

    from drake_grasp.browser import HeadlessChromium
    from drake_grasp.cli.main import scenarios_dir
    from drake_grasp.scenario import load_scenario
    from drake_grasp.station import plan_scenario

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=1000)
    parser.add_argument("--height", type=int, default=700)
    parser.add_argument("--out", type=Path, default=DOCS / "meshcat_plan.png")
    args = parser.parse_args(argv)

    meshcat = Meshcat()
    report, _ = plan_scenario(load_scenario(scenarios_dir() / "three_objects.yaml"), planner="collaborative",
                              meshcat=meshcat)
    with tempfile.TemporaryDirectory() as tmp, HeadlessChromium(width=args.width, height=args.height) as browser:
        page = Path(tmp) / "plan.html"
        page.write_text(meshcat.StaticHtml())
        Image.fromarray(browser.screenshot(page)).save(args.out, optimize=True)
    print(f"{report.n_grasps} grasps over {len(report.objects)} objects; wrote {args.out}")
    return args.out


if __name__ == "__main__":
    main()
