"""What every benchmark prints and measures the same way: the CPU it ran on, process CPU
seconds, peak and current RSS, the load average."""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys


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


# ------------------------------------------------------------------------------ one process per case


def add_case_options(ap, sizes, quick_size):
    """The options of a scale benchmark that runs each (size, method) in a fresh process (its
    own peak RSS): --sizes, --methods, --K, --d, --seed, --max-iter, --quick (one small size),
    and the child's hidden --child / --size / --method."""
    ap.add_argument("--sizes", type=int, nargs="+", default=sizes)
    ap.add_argument("--methods", nargs="+", default=["mul", "min"])
    ap.add_argument("--K", type=int, default=25)
    ap.add_argument("--d", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-iter", type=int, default=200)
    ap.add_argument("--quick", action="store_true", help=f"one small size ({quick_size}), a smoke run")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--method", help=argparse.SUPPRESS)
    ap.set_defaults(quick_size=quick_size)


def run_cases(script, args, extra, report, capture_stderr=True):
    """Run ``script --child`` once per size and method with the shared options and
    ``extra(method)``'s, then ``report`` the JSON its ``RESULT `` line carries, with the load
    average before and after; a failed case prints its exit code (and its stderr's tail where
    captured, else it went to the terminal) and the others still run."""
    if args.quick:
        args.sizes = [args.quick_size]
    for size in args.sizes:
        for method in args.methods:
            cmd = [sys.executable, script, "--child", "--size", str(size), "--method", method,
                   "--K", str(args.K), "--d", str(args.d), "--seed", str(args.seed),
                   "--max-iter", str(args.max_iter)] + extra(method)
            before = load()
            p = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, env=dict(os.environ),
                               stderr=subprocess.PIPE if capture_stderr else None)
            line = next((ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")), None)
            if p.returncode != 0 or line is None:
                tail = p.stderr[-2000:] if capture_stderr else "its stderr above"
                print(f"\n## {size:,} {method}: failed (exit {p.returncode})\n{tail}")
                continue
            report(json.loads(line[len("RESULT "):]))
            print(f"- {before} before, {load()} after", flush=True)

