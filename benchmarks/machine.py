"""The machine line every benchmark prints beside its table: CPU, cores, Python, the benchmark's own
details (library versions, threads, memory), OpenMP's wait policy (its default spin-waiting slows torch's
CPU kernels several-fold on cores shared with other jobs), and the load average when it is printed; and what the
benchmarks share to measure with (one thread per library, this process's memory)."""

from __future__ import annotations

import os
import platform

# one thread per numerical library: in os.environ before numpy is imported, or a subprocess's env
ONE_THREAD = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")}


def status_kib(field: str) -> int:
    """A field of /proc/self/status in KiB: VmRSS (resident now), VmHWM (the peak)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def cpu_model() -> str:
    """/proc/cpuinfo's model name; the platform's processor string where there is none."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or "unknown"


def machine_line(*details: str) -> str:
    """`CPU; N cores visible, M usable; Python X; details...; OMP_WAIT_POLICY p; load average a, b, c`."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return "; ".join([cpu_model(), f"{os.cpu_count()} cores visible, {usable} usable",
                      f"Python {platform.python_version()}", *details,
                      f"OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY', 'default')}", f"load average {load}"])
