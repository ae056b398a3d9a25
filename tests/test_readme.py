"""The README's quickstart stays true: two commands, and CI runs the test one verbatim."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_quickstart_has_two_commands_and_ci_runs_the_test_command():
    readme = (REPO / "README.md").read_text()
    quick = readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```\n(.*?)\n```", quick, flags=re.S)
    assert len(blocks) == 2 and all("\n" not in b for b in blocks)
    main_job, tests = blocks
    assert "pzctl demo" in main_job and "pytest" in tests
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert tests in ci, "the README's test command must appear verbatim in .ci/run"


def test_ci_type_checks_then_stops_on_a_failing_test_and_fails_on_either():
    ci = (REPO / ".ci" / "run").read_text().splitlines()
    assert "set -euo pipefail" in ci  # a failing test command ends the run with its status
    readme = (REPO / "README.md").read_text()
    tests = re.findall(r"```\n(.*?)\n```", readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0], flags=re.S)[1]
    # the type check runs first (so pytest's summary closes the log), its status is kept, and the run
    # exits with it once the tests have passed
    assert ci.index("bash .ci/typecheck || typecheck=$?") < ci.index(tests) < ci.index('exit "$typecheck"')
    assert ci[-1] == 'exit "$typecheck"'
    tc = (REPO / ".ci" / "typecheck").read_text()
    assert "mypy" in tc and "lint-imports" in tc and "set -euo pipefail" in tc
