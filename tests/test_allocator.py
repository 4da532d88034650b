"""drake_grasp.allocator: freed memory is kept for reuse, in this process and in processes started later."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from drake_grasp import allocator

# How many bytes of a 3.75 MB array (below the 4 MB from which numpy asks for huge pages) glibc serves as a
# separate mapping (mallinfo2's hblkhd): all of them with its defaults (above the 128 KB threshold it
# starts with), none with the memory kept.
_PROBE = """
import ctypes, json, os, sys
import numpy as np
if sys.argv[1] == "tune":
    from drake_grasp.allocator import tune_allocator
    tune_allocator(children=False)
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Info
before = libc.mallinfo2().hblkhd
a = np.ones(15 << 15)
print(json.dumps({"mapped": libc.mallinfo2().hblkhd - before, "tunables": os.environ.get("GLIBC_TUNABLES", "")}))
"""

glibc_only = pytest.mark.skipif(not allocator._is_glibc() or not hasattr(__import__("ctypes").CDLL(None), "mallinfo2"),
                                reason="mallopt and mallinfo2 are glibc's (2.33 and later)")
ARRAY_BYTES = (15 << 15) * 8


def _clean_env() -> dict:
    """The environment without any malloc setting (GLIBC_TUNABLES, MALLOC_*_)."""
    return {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES" and not k.startswith("MALLOC_")}


def _probe(mode: str, env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


@glibc_only
def test_a_large_array_comes_from_the_heap_once_tuned():
    assert _probe("default", _clean_env())["mapped"] >= ARRAY_BYTES
    assert _probe("tune", _clean_env())["mapped"] == 0


@glibc_only
def test_children_start_with_the_same_settings():
    code = ("import subprocess, sys\nfrom drake_grasp.allocator import tune_allocator\n"
            "r = tune_allocator()\nassert r['applied'] and r['exported'], r\n"
            f"subprocess.run([sys.executable, '-c', {_PROBE!r}, 'default'], check=True)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=_clean_env())
    child = json.loads(out.stdout.strip().splitlines()[-1])
    assert "glibc.malloc.mmap_threshold=33554432" in child["tunables"]
    assert child["mapped"] == 0


@pytest.fixture
def fresh(monkeypatch):
    """The module as in a process that has not called it yet, with no malloc tunables."""
    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setattr(allocator, "_exported", set())
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    return monkeypatch


@glibc_only
def test_exports_when_asked_later_and_keeps_the_users_entries(fresh):
    r = allocator.tune_allocator(children=False)
    assert r["applied"] and not r["exported"] and "GLIBC_TUNABLES" not in os.environ
    r = allocator.tune_allocator()  # the same settings, now for the children too
    assert r["exported"] and os.environ["GLIBC_TUNABLES"].count("glibc.malloc.") == 3
    # Other settings replace what this module exported before; the user's own entries stay and win.
    fresh.setenv("GLIBC_TUNABLES", os.environ["GLIBC_TUNABLES"] + ":glibc.malloc.arena_max=2:glibc.malloc.top_pad=4096")
    r = allocator.tune_allocator(mmap_threshold=16 << 20)
    entries = os.environ["GLIBC_TUNABLES"].split(":")
    assert "glibc.malloc.arena_max=2" in entries and "glibc.malloc.top_pad=4096" in entries
    assert "glibc.malloc.mmap_threshold=16777216" in entries and "glibc.malloc.mmap_threshold=33554432" not in entries
    assert not any(e.startswith("glibc.malloc.top_pad=6") for e in entries)
    assert r["kept"] == ["top_pad"]
    allocator.tune_allocator()  # back to the defaults for the rest of the session


@glibc_only
def test_result_is_reported_and_cached(fresh):
    r = allocator.tune_allocator(children=False)
    assert r["applied"] is True and r["reason"] == "" and r["mmap_threshold"] == allocator.MMAP_THRESHOLD
    assert allocator.tune_allocator(children=False) is not allocator._applied  # a copy
    assert allocator.tune_allocator(children=False) == r


def test_bad_settings_and_modes_are_refused(monkeypatch):
    with pytest.raises(ValueError, match="0 .. 2147483647"):
        allocator.tune_allocator(top_pad=-1)
    with pytest.raises(ValueError, match="0 .. 2147483647"):
        allocator.tune_allocator(trim_threshold=2**31)
    monkeypatch.setenv(allocator.ENV, "off")
    with pytest.raises(ValueError, match="tuned, default"):
        allocator.configure_from_environment()
    monkeypatch.setenv(allocator.ENV, "default")
    r = allocator.configure_from_environment()
    assert not r["applied"] and r["reason"] == "DRAKE_GRASP_ALLOCATOR=default"


def test_the_command_line_refuses_an_unknown_mode():
    env = {**os.environ, "DRAKE_GRASP_ALLOCATOR": "off"}
    out = subprocess.run([sys.executable, "-m", "drake_grasp.cli.main", "models"], capture_output=True, text=True,
                         env=env)
    assert out.returncode == 2 and "DRAKE_GRASP_ALLOCATOR must be one of tuned, default" in out.stderr + out.stdout
