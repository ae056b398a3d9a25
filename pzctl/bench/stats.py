"""Summaries of timing samples, shared by the benchmarks."""

from __future__ import annotations

import numpy as np


def summarize_us(ns: np.ndarray) -> dict[str, float]:
    """p50/p99/p99.9/max/mean in µs from durations in ns."""
    us = np.asarray(ns, dtype=float) / 1e3
    return {
        "n": int(us.size),
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "p99_9_us": float(np.percentile(us, 99.9)),
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
    }


def machine() -> dict[str, object]:
    import os
    import platform

    return {"python": platform.python_version(), "cpus": os.cpu_count(), "numpy": np.__version__,
            "machine": platform.machine()}
