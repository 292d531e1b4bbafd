"""The torch thread count of ``cam4docc demo`` under the load actually present.

On a machine whose cores are busy with other processes, torch's default of one thread per core
makes every parallel region wait for a thread that is not scheduled (OpenMP barriers): a tiny
OCFNet step measured 35 s with two threads against one busy process, 0.99 s on an idle machine.
So the demo times a small 3D convolution (the kind of work of a training step) at one thread and
at one per core, and keeps the faster; more threads must win clearly (``SPEEDUP``), since a
short probe flatters them.
"""

from __future__ import annotations

import os
import time
from typing import Any

#: How much faster the many-thread probe must be to be chosen over one thread.
SPEEDUP = 1.25
#: Repetitions of the probe (best of) and convolutions per repetition.
REPEATS, CALLS = 3, 5


def probe_seconds(threads: int) -> float:
    """Best-of-``REPEATS`` wall seconds of ``CALLS`` 3D convolutions (1 x 16 x 32 x 32 x 8, 3^3
    kernel) at ``threads`` torch threads (the previous thread count is restored)."""
    import torch
    import torch.nn.functional as F

    before = torch.get_num_threads()
    generator = torch.Generator().manual_seed(0)
    volume = torch.randn(1, 16, 32, 32, 8, generator=generator)
    kernel = torch.randn(16, 16, 3, 3, 3, generator=generator)
    torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            F.conv3d(volume, kernel, padding=1)  # warm-up: thread pool, kernels
            best = float("inf")
            for _ in range(REPEATS):
                started = time.perf_counter()
                for _ in range(CALLS):
                    F.conv3d(volume, kernel, padding=1)
                best = min(best, time.perf_counter() - started)
    finally:
        torch.set_num_threads(before)
    return best


def choose_threads(cores: int | None = None) -> tuple[int, dict[str, Any]]:
    """(threads, what was measured): one thread, or one per core (``cores``, default the
    process's CPUs) when the probe runs ``SPEEDUP`` x faster with them."""
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    single = probe_seconds(1)
    load = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None
    measured: dict[str, Any] = {"cores": cores, "probe_s": {"1": round(single, 4)}, "load_average_1min": load}
    if cores <= 1:
        return 1, {**measured, "threads": 1}
    many = probe_seconds(cores)
    measured["probe_s"][str(cores)] = round(many, 4)
    threads = cores if many * SPEEDUP < single else 1
    return threads, {**measured, "threads": threads}
