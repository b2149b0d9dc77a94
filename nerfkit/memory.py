"""Keep freed memory in the process for reuse (glibc's malloc), so that the large buffers a
training step allocates and frees (the dense gradients of the grids) are not mapped afresh and
page-faulted in by the kernel at every step.

glibc serves every allocation above ``M_MMAP_THRESHOLD`` (at most 32 MB) with its own ``mmap``
and unmaps it on free, and returns the top of the heap to the system above ``M_TRIM_THRESHOLD``
(128 kB by default). A training step at 256^3 allocates about 450 MB of such buffers (the distance
and colour grids' gradients, the slices of the regularisers' random blocks): 116 thousand page
faults a step, 40% of the CPU time in the kernel. Served from the heap and kept there, the same
memory is reused with few faults: 2.25x the training steps/s at 400 px (256^3), the same losses
(bench/bench_malloc.py). At 128 px (128^3) the buffers are smaller than 32 MB and glibc's
dynamic threshold already keeps most of them on the heap: no measurable change (0.98x over 600
steps, within the runs' spread; bench/results/malloc-128-600steps). The cost is peak memory
where the grids are large (400 px: 2.8 GB against 2.2 GB): torch's 64-byte aligned allocations
do not always fit the chunk a free left, so the heap grows before it is reused. PyTorch's CPU
performance guide recommends jemalloc or tcmalloc for the same reason; this needs no other
library.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_MAX = -4
#: the free memory at the top of the heap that is kept rather than returned to the system
KEEP_BYTES = 1 << 30
#: ``NERFKIT_MALLOC=system`` leaves the allocator as the system set it
ENV = "NERFKIT_MALLOC"


def reuse_freed_memory() -> bool:
    """Serve large allocations from the heap and keep up to :data:`KEEP_BYTES` of freed memory
    for reuse (``mallopt(M_MMAP_MAX, 0)``, ``mallopt(M_TRIM_THRESHOLD, KEEP_BYTES)``), for the
    rest of the process.

    Returns True where it was set: Linux with glibc, unless ``NERFKIT_MALLOC=system``; False
    elsewhere (the allocator is then left alone). Allocations made before keep their own mapping.
    """
    if os.environ.get(ENV, "") == "system" or not sys.platform.startswith("linux"):
        return False
    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, KEEP_BYTES))
