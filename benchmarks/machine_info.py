"""Which machine a benchmark ran on, for its header and its JSON line.

The headline ratios divide one kind of work by another (an update of 8 heads by one of 1 head, a
bound-constrained solve of small dispatch-bound steps by a policy call of large matrix products), and
the two kinds speed up differently from one CPU to the next: a ratio is only comparable with one taken
on the same CPU. So every figure carries the CPU it came from.

    >>> from machine_info import cpu_description  # doctest: +SKIP
    >>> cpu_description()  # doctest: +SKIP
    'Intel(R) Xeon(R) Processor (family 6, model 207, kernels AVX512), 2 CPUs, torch 2.13.0+cpu, 1 thread(s)'
"""
from __future__ import annotations

import os
import platform

import torch

__all__ = ["cpu_description"]


def _cpuinfo(path: str = "/proc/cpuinfo") -> dict[str, str]:
    """The first processor's fields of ``/proc/cpuinfo`` (empty where there is none, e.g. macOS)."""
    fields: dict[str, str] = {}
    try:
        with open(path) as f:
            for line in f:
                if not line.strip():
                    break  # the first processor only
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    return fields


def cpu_description(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's name, family and model (a virtual machine often names only the brand), the vector
    instruction set PyTorch's CPU kernels dispatch to (``torch.backends.cpu.get_cpu_capability()``: AVX512
    speeds up the baselines' matrix products most), the CPU count, torch's version and its thread count
    at the time of the call."""
    info = _cpuinfo(cpuinfo)
    name = info.get("model name") or platform.processor() or platform.machine() or "unknown CPU"
    details = [f"family {info['cpu family']}, model {info['model']}"] if "cpu family" in info and "model" in info else []
    details.append(f"kernels {torch.backends.cpu.get_cpu_capability()}")
    detail = f" ({', '.join(details)})" if details else ""
    return (f"{name}{detail}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
            f"{torch.get_num_threads()} thread(s)")
