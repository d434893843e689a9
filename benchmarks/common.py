"""What every benchmark prints and measures the same way: the CPU it ran on, process CPU
seconds, peak and current RSS, the load average."""
from __future__ import annotations

import os
import platform
import resource


def cpu_model() -> str:
    """The model name of /proc/cpuinfo (often generic under a hypervisor: see cpu_isa)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def cpu_isa() -> str:
    """The widest x86 vector extension the kernel reports."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((ln.split(":", 1)[1].split() for ln in f if ln.startswith("flags")), [])
    except OSError:
        return "?"
    for isa in ("avx512f", "avx2", "avx", "sse4_2"):
        if isa in flags:
            return isa.upper()
    return "?"


def cpu_seconds() -> float:
    """User + system CPU seconds of this process (every thread)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mb() -> float:
    """Current resident set (VmRSS), MB."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def load() -> str:
    return "load %.2f %.2f %.2f" % os.getloadavg()


def machine_line() -> str:
    """CPU model, vector extension and core count."""
    return f"{cpu_model()} ({cpu_isa()}), {os.cpu_count()} cores"
