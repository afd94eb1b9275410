"""Sharing the CPU with other busy processes: OpenMP's wait policy, chosen before torch starts.

torch's CPU kernels run on an OpenMP team (one thread per core). Between parallel regions GNU OpenMP's
threads spin for a while before they sleep, which is fastest when the process has the cores to
itself. When more threads want to run than there are cores, a spinning thread holds a core that its
partner needs to reach the barrier: two ``meshreg register`` started together on this 2-core machine
took 95-122 s each, one alone 16-20 s (BENCHMARKS "Session 29"). With ``OMP_WAIT_POLICY=PASSIVE``
waiting threads sleep at once: the same two took 20-25 s each, but a lone run is 15-25% slower, so
the passive policy is chosen only when the CPU is already busy as the command starts. The number of threads is left as
torch chooses it: a result depends on it (its reductions' rounding), never on the load.
"""
from __future__ import annotations

import os
import sys


def busy_elsewhere() -> int | None:
    """How many tasks besides this one are running or ready to run now (Linux's ``/proc/loadavg``),
    or None where that cannot be read."""
    try:
        with open("/proc/loadavg") as f:
            running = int(f.read().split()[3].split("/")[0])
    except (OSError, ValueError, IndexError):
        return None
    return max(0, running - 1)


def cores() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def share_if_busy() -> str:
    """Before torch is imported: set ``OMP_WAIT_POLICY=PASSIVE`` when the cores this process would
    use (``OMP_NUM_THREADS``, else all of them) plus the tasks already running exceed the cores.
    A policy the user set, or a torch already imported, is left alone. Returns the policy in force
    ("active", "passive" or the user's), for the report."""
    if "OMP_WAIT_POLICY" in os.environ:
        return os.environ["OMP_WAIT_POLICY"].lower()
    if "torch" in sys.modules:
        return "active"
    n = cores()
    try:
        threads = int(os.environ.get("OMP_NUM_THREADS", n))
    except ValueError:
        threads = n
    policy = wait_policy(busy_elsewhere() or 0, threads, n)
    if policy == "passive":
        os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return policy


def wait_policy(others: int, threads: int, n_cores: int) -> str:
    """"passive" when ``threads`` of ours beside ``others`` busy tasks would oversubscribe ``n_cores``."""
    return "passive" if others > 0 and others + threads > n_cores else "active"
