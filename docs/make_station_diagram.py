"""Write docs/station.dot (and docs/station.svg when Graphviz's ``dot`` is installed): the station diagram of
the demo's table with the collaborative planner, as ``diagram.GetGraphvizString()`` gives it.

    python docs/make_station_diagram.py

Drake numbers systems per process and lists connections in no fixed order; the file renumbers the systems in
order of appearance and sorts the connections, so it is reproducible (``tests/test_station_docs.py`` checks
the committed file against the builder).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

DOCS = Path(__file__).resolve().parent


def canonical(dot: str) -> str:
    """The Graphviz text with Drake's per-process system ids replaced by their order of appearance."""
    ids: dict[str, str] = {}

    def rename(match: re.Match) -> str:
        prefix, number = match.group(1), match.group(2)
        ids.setdefault(number, str(len(ids)))
        return prefix + ids[number]

    lines = re.sub(r"(digraph _|cluster|\bs)(\d+)", rename, dot).split("\n")
    # Drake lists the connections in an order that varies between processes: sort them.
    edges = [i for i, line in enumerate(lines) if " -> " in line]
    if edges:
        block = sorted(lines[i] for i in edges)
        for i, line in zip(edges, block):
            lines[i] = line
    return "\n".join(lines)


def station_dot() -> str:
    from drake_grasp.cli.main import DEMO_SCENARIO, scenarios_dir
    from drake_grasp.scenario import load_scenario
    from drake_grasp.station import build_station

    station = build_station(load_scenario(scenarios_dir() / DEMO_SCENARIO), planner="collaborative")
    return canonical(station.graphviz())


def main() -> None:
    dot = station_dot()
    (DOCS / "station.dot").write_text(dot)
    print(f"wrote {DOCS / 'station.dot'}")
    if shutil.which("dot"):
        subprocess.run(["dot", "-Tsvg", str(DOCS / "station.dot"), "-o", str(DOCS / "station.svg")], check=True)
        print(f"wrote {DOCS / 'station.svg'}")


if __name__ == "__main__":
    main()
