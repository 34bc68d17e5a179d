"""Machine description and process-memory probes shared by the benchmarks (Linux /proc)."""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import platform
import subprocess
from pathlib import Path

import torch

import torchspline as ts


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op thread count set to n inside the block, the caller's restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def proc_status_bytes(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise KeyError(field)


def reset_hwm() -> None:
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


try:
    LIBC = ctypes.CDLL("libc.so.6")
except OSError:  # not glibc: RSS baselines may then include freed-but-cached heap memory
    LIBC = None


def release_memory() -> None:
    gc.collect()
    if LIBC is not None and hasattr(LIBC, "malloc_trim"):
        LIBC.malloc_trim(0)


def hwm_reset_works() -> bool:
    """True if writing "5" to /proc/self/clear_refs resets VmHWM to the current RSS (Linux ≥ 4.0)."""
    try:
        release_memory()
        block = torch.ones(32 * 2**20 // 8, dtype=torch.float64)  # touch 32 MiB
        high = proc_status_bytes("VmHWM")
        del block
        release_memory()
        reset_hwm()
        return proc_status_bytes("VmHWM") < high - 16 * 2**20
    except (OSError, KeyError, ValueError):
        return False


def mem_available_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def machine_info(threads: int) -> dict:
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    mem = None
    try:
        with open("/proc/meminfo") as f:
            mem = int(f.readline().split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return {
        "nproc": usable,
        "cpu_count": os.cpu_count(),
        "cpu_model": model,
        "torch": torch.__version__,
        "torchspline": ts.__version__,
        "python": platform.python_version(),
        "threads": threads,
        "mem_total_bytes": mem,
        "loadavg_start": os.getloadavg(),
        "git": git_state(),
    }


def git_state() -> str | None:
    """HEAD commit of the checkout, with "+dirty" if tracked library files differ from it."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", "torchspline"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")
