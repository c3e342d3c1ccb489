"""A steady heap for timing: glibc's malloc set so that large buffers stay mapped between calls.

By default glibc serves a large allocation (over its dynamic mmap threshold) with a fresh mmap and
returns it, or trims the heap's top, on free; a detector that allocates its per-frame buffers anew then
pays page faults on every frame, and how many depends on the heap's history in the process. Measured on
OpenCV ArUco (tag36h11 `standard` frames, 1280x720, one thread): 8.9 ms a frame in a fresh process,
12.4-15 ms after `import tagsight._core` (nothing run), 8.5 ms with this setting either way. Every
benchmark that times a detector against its peers calls `steady()` first, so no detector's time is a
page-fault artefact (tagsight's own buffers are reused across frames; its time moved by under 3%).
"""

from __future__ import annotations

import ctypes
import ctypes.util

# mallopt(3) parameters.
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3


def steady(size: int = 64 << 20) -> bool:
    """Keeps allocations up to `size` bytes on the heap and the heap's top mapped (glibc only; elsewhere
    nothing changes). Returns whether it was applied."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    ok = True
    for param, value in ((_M_MMAP_THRESHOLD, size), (_M_TRIM_THRESHOLD, 4 * size), (_M_TOP_PAD, size)):
        ok &= bool(mallopt(param, value))
    return ok
