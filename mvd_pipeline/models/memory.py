"""Keep freed memory for the next update instead of handing it back to the kernel (glibc only).

An update on the CPU allocates and frees the same large activations every time (the encoder's first
feature map at learn_small is 1,024 x 16 x 32 x 32 floats, 67 MB). glibc serves every block above its
mmap threshold (at most 32 MB) with a fresh `mmap` and unmaps it on `free`, so each update faults
all of those pages in again: measured on 2 AVX2 cores, 3 s of 20 s were kernel time and a learn_small
mvdreamingv2 update took 1.29 s; with the heap kept, 0.71-0.80 s (bench/profile_update.py, docs/speed.md).

`keep_freed_memory()` sets two glibc options for the process: no mmap for large blocks (they come from
the heap, and a freed block is reused by the next update) and a 1 GiB trim threshold (free memory at
the top of the heap stays mapped). The peak RSS is then a little higher (1.40 to 1.61 GB at
learn_small) and the process keeps its peak until it ends. Other C libraries (musl, macOS) are left
as they are.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import platform

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
M_MMAP_MAX = -4
TRIM_THRESHOLD = 1 << 30


@functools.cache
def keep_freed_memory() -> bool:
    """Once per process; returns whether glibc took both settings."""
    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
