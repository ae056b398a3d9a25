"""``pzctl bench ...``: benchmarks. Speed and memory targets live here, never in timed unit tests.

Each benchmark lives in its own module with ``register(bench_subparsers)`` and prints a table, or
JSON with ``--json``.
"""

from __future__ import annotations

import importlib

BENCH_MODULES: tuple[str, ...] = (
    "pzctl.commands.bench_core",
    "pzctl.commands.bench_loop",
    "pzctl.commands.bench_io",
    "pzctl.bench.analyze",
    "pzctl.bench.solver",
)


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks (figures, with --json)",
                       description="Benchmarks: tick cost, QP solve time, loop timing.")
    bsub = p.add_subparsers(dest="bench_command", metavar="BENCHMARK")
    bsub.required = True
    for name in BENCH_MODULES:
        importlib.import_module(name).register(bsub)
