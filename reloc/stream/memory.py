"""A flat heap for long streams.

glibc serves a large block (a decoded 1080p frame is 6 MB) from mmap, and on freeing one raises its mmap
threshold to that size, so later frames come from the heap, where blocks freed by another thread (the
reader decodes, the main thread drops) fragment it: resident memory crept up about 8 MB a minute of
1080p video. A fixed threshold keeps frame buffers in mmap, returned to the system when freed
(3-minute soak, two runs side by side: +15 MB vs +6 MB from minute 1 to 3; docs/experiments.md).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util

M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter
FRAME_BUFFER_BYTES = 256 * 1024  # blocks at least this large are mmapped (a 480x270 RGB frame is 389 KB)


def keep_frame_buffers_out_of_the_heap() -> None:
    """Fix glibc's mmap threshold (nothing to do where the C library is not glibc)."""
    with contextlib.suppress(OSError, AttributeError, TypeError):
        ctypes.CDLL(ctypes.util.find_library("c")).mallopt(M_MMAP_THRESHOLD, FRAME_BUFFER_BYTES)
