"""drake_grasp.allocator: freed memory is kept for reuse, in this process and in processes started later."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

from drake_grasp.allocator import tune_allocator

# Arrays of 0.25..3.75 MB (below the 4 MB from which numpy asks for huge pages), each larger than the
# last, allocated, written and freed in turn: with glibc's defaults each is above the adaptive mmap
# threshold the previous one set, so a fresh mapping faulted in page by page; with the memory kept, the
# pages of the first ones are reused and only the growth is faulted in.
_CHURN = """
import json, os, resource, sys
import numpy as np
if sys.argv[1] == "tune":
    from drake_grasp.allocator import tune_allocator
    tune_allocator(children=False)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for quarters in range(1, 16):
    a = np.ones(quarters << 15)  # quarters / 4 MB of float64
    del a
print(json.dumps({"faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before,
                  "tunables": os.environ.get("GLIBC_TUNABLES", "")}))
"""

glibc_only = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                                reason="mallopt settings are glibc's")


def _churn(mode: str, env=None) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHURN, mode], capture_output=True, text=True, check=True,
                         env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc_only
def test_kept_memory_is_reused_instead_of_faulted_in():
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    default, tuned = _churn("default", env), _churn("tune", env)
    pages = sum(range(1, 16)) * 64  # 4 KB pages written
    assert default["faults"] > pages // 2, default
    assert tuned["faults"] < default["faults"] / 3, (default, tuned)


@glibc_only
def test_children_start_with_the_same_settings():
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    code = ("import os, subprocess, sys\nfrom drake_grasp.allocator import tune_allocator\n"
            "r = tune_allocator()\nassert r['applied'], r\n"
            f"subprocess.run([sys.executable, '-c', {_CHURN!r}, 'default'], check=True)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    child = json.loads(out.stdout.strip().splitlines()[-1])
    assert "glibc.malloc.mmap_threshold=33554432" in child["tunables"]
    default = _churn("default", env)
    assert child["faults"] < default["faults"] / 3, (default, child)


def test_settings_are_checked_and_reported():
    with pytest.raises(ValueError, match=">= 0"):
        tune_allocator(top_pad=-1)
    r = tune_allocator(children=False)
    assert set(r) >= {"applied", "reason", "mmap_threshold", "trim_threshold", "top_pad"}
    assert r["applied"] == (platform.system() == "Linux" and platform.libc_ver()[0] == "glibc") or r["reason"]
    assert tune_allocator(children=False) == r  # idempotent
