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

:func:`tune_allocator` sets the three ``mallopt`` parameters that keep such memory: blocks up to
``mmap_threshold`` come from the heap, up to ``trim_threshold`` of free heap is kept, and the heap
grows ``top_pad`` at a time. The process then holds on to up to about ``trim_threshold`` of memory it
no longer uses (256 MB by default), which is the price. It also exports the same settings as
``GLIBC_TUNABLES`` so that worker processes started afterwards (the dask workers of ``--workers``)
start with them. Elsewhere than on glibc it does nothing and says so.

``drake-grasp`` applies it to every command (:func:`drake_grasp.cli.main.main`); call it at the start of
your own process to plan at the same speed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

#: mallopt parameter numbers (glibc malloc.h).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
#: Defaults: glibc's largest allowed mmap threshold on 64-bit (HEAP_MAX_SIZE / 2), a quarter GB kept.
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 256 << 20
TOP_PAD = 64 << 20

_applied: dict | None = None


def tune_allocator(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD,
                   top_pad: int = TOP_PAD, *, children: bool = True) -> dict:
    """Make glibc malloc keep freed memory for reuse (see the module notes). Idempotent.

    Parameters
    ----------
    mmap_threshold, trim_threshold, top_pad : int
        Bytes; ``mmap_threshold`` at most 32 MB (glibc refuses more).
    children : bool, default True
        Also export them in ``GLIBC_TUNABLES`` for processes started later (unless that variable
        already names them).

    Returns
    -------
    dict
        ``{"applied": bool, "reason": str, ...the settings}``: ``applied`` False (and ``reason``) where
        the C library is not glibc or ``mallopt`` refused a value.
    """
    global _applied
    settings = {"mmap_threshold": int(mmap_threshold), "trim_threshold": int(trim_threshold),
                "top_pad": int(top_pad)}
    if min(settings.values()) < 0:
        raise ValueError(f"allocator settings must be >= 0 bytes, got {settings}")
    if _applied is not None and {k: _applied[k] for k in settings} == settings:
        return dict(_applied)
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return {"applied": False, "reason": f"not glibc ({platform.system()} {platform.libc_ver()[0]})",
                **settings}
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    refused = [name for name, param in (("mmap_threshold", _M_MMAP_THRESHOLD), ("trim_threshold", _M_TRIM_THRESHOLD),
                                        ("top_pad", _M_TOP_PAD))
               if libc.mallopt(ctypes.c_int(param), ctypes.c_int(min(settings[name], 2**31 - 1))) != 1]
    if refused:
        return {"applied": False, "reason": f"mallopt refused {', '.join(refused)}", **settings}
    if children and "glibc.malloc" not in os.environ.get("GLIBC_TUNABLES", ""):
        tunables = ":".join(f"glibc.malloc.{k}={v}" for k, v in settings.items())
        old = os.environ.get("GLIBC_TUNABLES")
        os.environ["GLIBC_TUNABLES"] = f"{old}:{tunables}" if old else tunables
    _applied = {"applied": True, "reason": "", **settings}
    return dict(_applied)
