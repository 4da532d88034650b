"""docs/station.dot is the demo station's diagram as the builder makes it (regenerate with
``python docs/make_station_diagram.py``)."""

import importlib.util
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _generator():
    spec = importlib.util.spec_from_file_location("make_station_diagram", DOCS / "make_station_diagram.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_committed_station_diagram_is_current():
    assert (DOCS / "station.dot").read_text() == _generator().station_dot()


def test_system_ids_are_renumbered_in_order_of_appearance():
    text = "digraph _162 {\nsubgraph cluster162diagram {\ns7 -> s3\ns7:y0 -> s12:u1\n"
    assert _generator().canonical(text) == "digraph _0 {\nsubgraph cluster0diagram {\ns1 -> s2\ns1:y0 -> s3:u1\n"
