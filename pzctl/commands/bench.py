"""``pzctl bench ...``: benchmarks. Speed and memory targets live here, never in timed unit tests.

Each benchmark lives in its own module with ``register(bench_subparsers)`` and prints a table, or
JSON with ``--json``.
"""

from __future__ import annotations

from pzctl.commands.common import register_group

BENCH_MODULES: tuple[str, ...] = (
    "pzctl.commands.bench_core",
    "pzctl.commands.bench_loop",
    "pzctl.commands.bench_io",
    "pzctl.bench.analyze",
    "pzctl.bench.solver",
)


def register(sub) -> None:
    register_group(sub, "bench", BENCH_MODULES, help="benchmarks (figures, with --json)",
                   description="Benchmarks: tick cost, QP solve time, loop timing.", metavar="BENCHMARK")
