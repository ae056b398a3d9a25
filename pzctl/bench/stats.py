"""Summaries of timing samples, shared by the benchmarks."""

from __future__ import annotations

import numpy as np


def summarize_us(ns: np.ndarray, block: int | None = None) -> dict[str, float]:
    """p50/p99/p99.9/max/mean in µs from durations in ns.

    With ``block``: ``p50_us`` is the median of the per-block medians (samples in consecutive blocks of
    that size), ``pooled_p50_us`` the plain median. A block the machine's load slowed as a whole moves
    one block median, not the figure (the pooled median moved 2.2–3.4 µs between two runs on a shared VM)."""
    us = np.asarray(ns, dtype=float) / 1e3
    out: dict[str, float] = {"n": int(us.size)}
    if block is not None and us.size >= 2 * block:
        nb = us.size // block
        out["p50_us"] = float(np.median(np.median(us[: nb * block].reshape(nb, block), axis=1)))
        out["pooled_p50_us"] = float(np.percentile(us, 50))
        out["blocks"] = nb
    return {
        **out,
        "p50_us": out.get("p50_us", float(np.percentile(us, 50))),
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
