"""The usage example in docs/core.md runs."""

import pathlib
import re

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "core.md"


def test_core_doc_heading_and_example_runs(capsys):
    text = DOC.read_text()
    assert text.startswith("## Core API (drake_grasp.core)")
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks
    for code in blocks:
        exec(compile(code, str(DOC), "exec"), {})
    out = capsys.readouterr().out
    assert "GraspSet(n=3" in out
