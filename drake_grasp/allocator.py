"""Keep freed memory in the process, so that large numpy temporaries reuse pages (glibc malloc settings).

By default glibc serves every allocation above a threshold (128 KB at start, raised adaptively up to
32 MB as such blocks are freed) with a fresh ``mmap`` and returns it to the kernel when it is freed,
and it trims the heap whenever more than twice that threshold lies free at its top. A plan allocates
and frees thousands of arrays of 0.1-10 MB (the (grasp x point) blocks of the cluster score, the (query
x known grasp) products of the regression); while the threshold is low, nearly every one is faulted in
page by page and zeroed by the kernel again. Measured on the 2-vCPU development VM, replaying 12 recorded
plans (4 objects, 3 times; load average 1.5-2): 94-106k page faults and 1.74-1.80 s with glibc's
defaults, 0 faults and 0.82-0.94 s after :func:`tune_allocator`. A process that has already handled
larger arrays (rendering a camera image, as the station and ``drake-grasp bench latency`` do) has raised
the adaptive threshold to its ceiling and sees no page faults in its plans either way; there the
setting changes little.

:func:`tune_allocator` sets the three ``mallopt`` parameters that keep such memory: blocks below
``mmap_threshold`` come from the heap, free memory at the top of a heap is returned to the kernel only
beyond ``trim_threshold``, and a heap grows ``top_pad`` at a time. The price is memory the process keeps
without using it: at least up to ``trim_threshold`` (256 MB) per heap (the main one and each thread's),
plus free chunks below live ones, as with any heap; ``malloc_trim(0)`` (libc) gives it back. It also
exports the settings as ``GLIBC_TUNABLES`` so that processes started afterwards (the dask workers of
``--workers``) start with them. A setting the user gave in ``GLIBC_TUNABLES`` is kept, in this process
and in its children. Elsewhere than on glibc it does nothing; the returned ``reason`` says why.

``drake-grasp`` applies it to every command through :func:`configure_from_environment`
(``DRAKE_GRASP_ALLOCATOR=default`` keeps glibc's own settings); call :func:`tune_allocator` at the start
of your own process to plan at the same speed.
"""

from __future__ import annotations

import ctypes
import os
import platform

#: mallopt parameter numbers (glibc malloc.h).
_PARAMS = {"trim_threshold": -1, "top_pad": -2, "mmap_threshold": -3}
#: Blocks below 32 MB come from the heap: the ceiling glibc's adaptive threshold would reach anyway
#: (HEAP_MAX_SIZE / 2 on 64-bit; glibc up to 2.34 refuses more).
MMAP_THRESHOLD = 32 << 20
#: Free memory kept at the top of a heap: a quarter GB, several plans' worth of temporaries.
TRIM_THRESHOLD = 256 << 20
#: The heap grows 64 MB at a time: a few hundred brk calls fewer per plan; pages are still only faulted
#: in when first written.
TOP_PAD = 64 << 20
#: mallopt takes a C int.
_MAX_VALUE = 2**31 - 1
#: ``DRAKE_GRASP_ALLOCATOR``: "tuned" (the default) or "default" (glibc's own settings).
ENV = "DRAKE_GRASP_ALLOCATOR"
MODES = ("tuned", "default")

_applied: dict | None = None
#: The GLIBC_TUNABLES entries this module added (so a later call replaces them, and never takes them for
#: the user's).
_exported: set[str] = set()


def _user_tunables() -> dict[str, str]:
    """The glibc.malloc.* entries of GLIBC_TUNABLES that this module did not add, by short name."""
    out = {}
    for item in os.environ.get("GLIBC_TUNABLES", "").split(":"):
        key, _, value = item.partition("=")
        if key.startswith("glibc.malloc.") and value and item not in _exported:
            out[key[len("glibc.malloc."):]] = value
    return out


def _is_glibc() -> bool:
    return platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def tune_allocator(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD,
                   top_pad: int = TOP_PAD, *, children: bool = True) -> dict:
    """Make glibc malloc keep freed memory for reuse (see the module notes). Idempotent.

    Parameters
    ----------
    mmap_threshold, trim_threshold, top_pad : int
        Bytes, 0 to 2**31 - 1.
    children : bool, default True
        Also export them in ``GLIBC_TUNABLES`` for processes started later.

    Returns
    -------
    dict
        ``applied`` (bool), ``reason`` (why not, or ""), ``exported`` (whether GLIBC_TUNABLES carries them),
        ``kept`` (names the user's GLIBC_TUNABLES set, left as they are) and the three settings. If
        ``mallopt`` refuses one, the ones before it in the order mmap_threshold, trim_threshold, top_pad
        stay applied (glibc has no way to read the previous values back) and ``applied`` is False.

    Raises
    ------
    ValueError
        A setting outside 0 .. 2**31 - 1.
    """
    global _applied, _exported
    settings = {"mmap_threshold": int(mmap_threshold), "trim_threshold": int(trim_threshold),
                "top_pad": int(top_pad)}
    bad = {k: v for k, v in settings.items() if not 0 <= v <= _MAX_VALUE}
    if bad:
        raise ValueError(f"allocator settings must lie in 0 .. {_MAX_VALUE} bytes, got {bad}")
    if not _is_glibc():
        return {"applied": False, "reason": f"not glibc ({platform.system()} {platform.libc_ver()[0] or '?'})",
                "exported": False, "kept": [], **settings}
    if _applied is not None and all(_applied[k] == v for k, v in settings.items()) \
            and (_applied["exported"] or not children):
        return dict(_applied)
    user = _user_tunables()
    libc = ctypes.CDLL(None)
    for name in ("mmap_threshold", "trim_threshold", "top_pad"):
        if name in user:
            continue  # the process started with the user's value
        if libc.mallopt(ctypes.c_int(_PARAMS[name]), ctypes.c_int(settings[name])) != 1:
            return {"applied": False, "reason": f"mallopt refused {name}={settings[name]}", "exported": False,
                    "kept": sorted(user.keys() & settings.keys()), **settings}
    exported = False
    if children:
        # The user's entries stay; what an earlier call added is replaced.
        kept = [t for t in os.environ.get("GLIBC_TUNABLES", "").split(":") if t and t not in _exported]
        ours = [f"glibc.malloc.{k}={v}" for k, v in settings.items() if k not in user]
        os.environ["GLIBC_TUNABLES"] = ":".join(kept + ours)
        _exported = set(ours)
        exported = True
    _applied = {"applied": True, "reason": "", "exported": exported,
                "kept": sorted(user.keys() & settings.keys()), **settings}
    return dict(_applied)


def configure_from_environment() -> dict:
    """:func:`tune_allocator` unless ``DRAKE_GRASP_ALLOCATOR=default``; what every ``drake-grasp`` command
    does first. Returns its result (``applied`` False, reason "DRAKE_GRASP_ALLOCATOR=default", when left).

    Raises
    ------
    ValueError
        ``DRAKE_GRASP_ALLOCATOR`` is neither "tuned" nor "default".
    """
    mode = os.environ.get(ENV, "tuned").strip().lower() or "tuned"
    if mode not in MODES:
        raise ValueError(f"{ENV} must be one of {', '.join(MODES)}, got {os.environ[ENV]!r}")
    if mode == "default":
        return {"applied": False, "reason": f"{ENV}=default", "exported": False, "kept": [],
                "mmap_threshold": None, "trim_threshold": None, "top_pad": None}
    return tune_allocator()
