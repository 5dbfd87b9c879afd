"""pytest plugin of the mutation run (bench/bench_mutation.py loads it with ``-p``).

- Each mutant runs only the tests of its scope (MUTATION_SELECT: a JSON file mapping a mutant
  name prefix to node-id patterns), among those mutmut chose by coverage, the fastest first
  (MUTATION_DURATIONS: mutmut's stats file), so that ``-x`` stops at the first that fails;
  MUTATION_PATTERNS (a JSON list of patterns) selects alike for the table pass.
- Tests that fail on the unmutated tree are deselected (MUTATION_DESELECT: one node id a line).
- MUTATION_FAILURES_OUT: the node ids of the tests that failed are written there (the
  unmutated run that finds the tests to deselect).
- The run must test the mutated copy, not an installed one (MUTATION_CHECK_IMPORTS): pytest
  stops if offboard or mavio is imported from outside the current directory.
"""

from __future__ import annotations

import fnmatch
import json
import os
from pathlib import Path
from typing import Any

import pytest


def _load_json(var: str) -> Any:
    path = os.environ.get(var)
    if not path or not Path(path).exists():
        return None
    return json.loads(Path(path).read_text())


def _load_list(var: str) -> list[str] | None:
    text = os.environ.get(var)
    return json.loads(text) if text else None


def pytest_sessionstart(session: pytest.Session) -> None:
    if os.environ.get("MUTATION_CHECK_IMPORTS") != "1":
        return
    import mavio
    import offboard
    here = Path.cwd().resolve()
    for module in (offboard, mavio):
        where = Path(module.__file__ or "").resolve()
        if here not in where.parents:
            pytest.exit(f"{module.__name__} is imported from {where}, not from {here}: an "
                        "installed copy would hide every mutant", returncode=4)


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config,
                                  items: list[pytest.Item]) -> None:
    drop: set[str] = set()
    deselect = os.environ.get("MUTATION_DESELECT")
    if deselect and Path(deselect).exists():
        drop = {line.strip() for line in Path(deselect).read_text().splitlines() if line.strip()}
    mutant = os.environ.get("MUTANT_UNDER_TEST", "")
    patterns: list[str] | None = _load_list("MUTATION_PATTERNS")
    if "__mutmut_" in mutant:
        for prefix, pats in (_load_json("MUTATION_SELECT") or {}).items():
            if mutant.startswith(prefix):
                patterns = pats
                break
    keep, gone = [], []
    for item in items:
        nodeid = item.nodeid
        if nodeid in drop or (patterns is not None
                              and not any(fnmatch.fnmatchcase(nodeid, p) for p in patterns)):
            gone.append(item)
        else:
            keep.append(item)
    if gone:
        config.hook.pytest_deselected(items=gone)
    stats = _load_json("MUTATION_DURATIONS") or {}
    durations: dict[str, float] = stats.get("duration_by_test", {})
    keep.sort(key=lambda item: durations.get(item.nodeid, 1.0))  # stable: file order on ties
    items[:] = keep


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    out = os.environ.get("MUTATION_FAILURES_OUT")
    if out and report.failed:
        with open(out, "a") as f:
            f.write(report.nodeid + "\n")
