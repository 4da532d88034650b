"""The package layout by pipeline stage: run-time code never imports the experiments.

Planning, perception, recognition and execution read the fitted calibration curves through
``drake_grasp.curves`` only; the calibration experiments and the benchmarks (``drake_grasp.calibration``,
``drake_grasp.experiments``) and the command line stay out of a planner's import graph.
"""

import subprocess
import sys

import pytest

RUNTIME_MODULES = [
    "drake_grasp.perception.segmentation",
    "drake_grasp.station",
    "drake_grasp.world",
    "drake_grasp.recognition.recognizer",
    "drake_grasp.planning.cluster",
    "drake_grasp.planning.database",
    "drake_grasp.planning.collaborative",
    "drake_grasp.execution.ik_filter",
    "drake_grasp.execution.executive",
]
FORBIDDEN = ("drake_grasp.calibration", "drake_grasp.experiments", "drake_grasp.cli")


@pytest.mark.parametrize("module", RUNTIME_MODULES)
def test_runtime_module_does_not_import_experiments(module):
    # A fresh interpreter: this test process has imported everything already.
    code = (f"import sys, {module}\n"
            f"bad = sorted(m for m in sys.modules if m.startswith({FORBIDDEN!r}))\n"
            "print('\\n'.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == [], f"importing {module} imports {out}"
