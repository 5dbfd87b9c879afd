"""Mutation testing of the safety code: the supervisor, the pre-flight check, signing and the
endpoint's peer handling (docs/testing.md, "Mutation testing").

mutmut 3 breaks one expression of a function at a time (each mutant a copy of the function behind
a trampoline) and runs the tests that cover that function, in a forked worker, ``pytest -x``, the
fastest tests first, under a wall-clock limit. Its unit is the function, so the scope is a list of
functions (SCOPE); what mutmut cannot reach, module-level tables and decorated functions, is
broken by the table pass here (TABLE_MUTANTS: each cell of offboard.app.PHASES and a few
constants and properties), one source edit at a time, each run like a mutmut worker.

From a fresh clone::

    python bench/bench_mutation.py                      # everything: over an hour on one core
    python bench/bench_mutation.py --scope app          # app, preflight, signing, endpoint
    python bench/bench_mutation.py --list               # the mutants in scope, nothing run

It exports the committed tree (``git archive``, --rev) into --workdir (a temporary directory
unless given), makes a virtual environment there with the project's dependencies and the
``mutation`` extra but not the project itself (or takes --python), checks that the tests import
the mutated copy, runs the curated tests once unmutated (a test that fails there is deselected,
and said), then mutmut, then the table pass, and prints the figures and every survivor with its
diff. ``--tree DIR`` runs in an existing checkout instead (mutmut writes only DIR/mutants/).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

#: What is mutated: per file, the functions (``Class.method`` or ``function``; ``*`` = every
#: function of the file), and, for a function listed with a pattern, only its lines that match
#: it (the endpoint's _feed: its peer bits).
SCOPE: dict[str, tuple[str, dict[str, str | None]]] = {
    "app": ("offboard/app.py", {
        **{f"Flight.{name}": None for name in (
            "_on_heartbeat", "_judge_landing", "_on_ground", "_release", "_check_safety",
            "_check_stale", "_check_flown", "_set_mode", "_recover", "_land", "_watchdog",
            "degraded", "_world_waited", "_send", "_send_position", "_timesync", "_beat",
            "_heartbeat", "_reanchor", "_connect", "_signing_hint")},
        # of the estimate's bookkeeping, the lines of the watchdog's clock, the heartbeat on the
        # autopilot's clock, the height flown, the landing window and the re-anchoring
        "Flight._on_estimate": (r"_last_est_wall = time|beat|CONTROL_PHASES|_max_height_m|"
                                r"origin_enu_m|\"land\"|_ground_window|_wake|est\.reset")}),
    "preflight": ("offboard/preflight.py", {"*": None}),
    "signing": ("mavio/signing.py", {"*": None}),
    "endpoint": ("mavio/endpoint.py", {
        "Endpoint._datagram": None, "Endpoint._write": None, "Endpoint.pin_peer": None,
        "Endpoint._heard": None, "Endpoint._learn": None, "Endpoint.*peer*": None,
        "Endpoint._feed": r"source|peer|_heard|_learn"}),
}

#: Calls whose string arguments are message text only (what a user reads; no decision reads
#: it): their string-literal mutants are counted, not run (docs/testing.md says why).
MESSAGE_CALLS = frozenset({"abort", "_release", "FlightError", "PreflightError", "SigningError",
                           "LinkError", "_warn", "warning", "write", "print"})

#: The tests each scope's mutants may run (node-id patterns), of those mutmut picked by coverage
#: from pyproject's [tool.mutmut] pytest_add_cli_args_test_selection: the fast, pure tests and the
#: flights that exercise that scope (a flight covers the pre-flight check and the endpoint too,
#: but those are killed by pure tests or not at all by a flight).
TESTS: dict[str, list[str]] = {
    "app": ["tests/test_safety_claims.py::*", "tests/test_supervisor.py::*",
            "tests/test_field_safety.py::*"],
    "preflight": ["tests/test_safety_claims.py::*",
                  "tests/test_field_safety.py::test_the_check_passes*",
                  "tests/test_field_safety.py::test_every_flight_file_value*"],
    "signing": ["tests/test_safety_claims.py::*", "tests/test_signing_links.py::*",
                "tests/test_field_safety.py::*sign*", "tests/test_field_safety.py::*key*",
                "tests/test_field_safety.py::*replay*"],
    "endpoint": ["tests/test_safety_claims.py::*", "tests/test_signing_links.py::*",
                 "tests/test_mavio.py::*", "tests/test_supervisor.py::test_a_spoofed*",
                 "tests/test_supervisor.py::test_a_udpout*", "tests/test_field_safety.py::*sign*",
                 "tests/test_field_safety.py::*replay*"],
}


#: Tests that cannot run on mutmut's copy: they read a class's source, which there holds every
#: mutant of its methods beside the original (always deselected from the mutation run).
INCOMPATIBLE = ["tests/test_supervisor.py::test_every_phase_has_a_rule_and_every_rule_a_phase"]


@dataclass
class TableMutant:
    """A source edit mutmut cannot make (a module-level table or constant, a property)."""

    name: str
    path: str
    old: str  #: occurs exactly once in the file
    new: str
    scope: str
    status: str = "not run"
    seconds: float = 0.0


#: The edits besides PHASES' cells (phase_mutants); each is one line of the file.
EDITS: list[tuple[str, str, str, str, str]] = [
    # (name, scope, path, old, new)
    ("LANDED_MAX_HEIGHT_M doubled", "app", "offboard/app.py",
     "LANDED_MAX_HEIGHT_M = 1.0", "LANDED_MAX_HEIGHT_M = 2.0"),
    ("LANDED_MAX_VZ_M_S doubled", "app", "offboard/app.py",
     "LANDED_MAX_VZ_M_S = 0.5", "LANDED_MAX_VZ_M_S = 1.0"),
    ("LEFT_GROUND_SHARE zero", "app", "offboard/app.py",
     "LEFT_GROUND_SHARE = 0.5", "LEFT_GROUND_SHARE = 0.0"),
    ("HEARTBEAT_PERIOD_S doubled", "app", "offboard/app.py",
     "HEARTBEAT_PERIOD_S = 1.0", "HEARTBEAT_PERIOD_S = 2.0"),
    ("TIMESYNC_PERIOD_S ten times", "app", "offboard/app.py",
     "TIMESYNC_PERIOD_S = 0.2", "TIMESYNC_PERIOD_S = 2.0"),
    ("the land detector's ON_GROUND read as IN_AIR", "app", "offboard/app.py",
     "MAV_LANDED_STATE_ON_GROUND = 1", "MAV_LANDED_STATE_ON_GROUND = 2"),
    ("the land detector's IN_AIR read as ON_GROUND", "app", "offboard/app.py",
     "MAV_LANDED_STATE_IN_AIR = 2", "MAV_LANDED_STATE_IN_AIR = 1"),
    ("LAND not a control phase", "app", "offboard/app.py",
     'CONTROL_PHASES = FLIGHT_PHASES + ("land",)', "CONTROL_PHASES = FLIGHT_PHASES"),
    ("the take-off not a flight phase", "app", "offboard/app.py",
     'FLIGHT_PHASES = ("takeoff", "track", "hold")', 'FLIGHT_PHASES = ("track", "hold")'),
    ("CheckRow.ok: a floor's bound excluded", "preflight", "offboard/preflight.py",
     "return self.value >= self.limit if self.low else self.value <= self.limit",
     "return self.value > self.limit if self.low else self.value <= self.limit"),
    ("CheckRow.ok: a ceiling's bound excluded", "preflight", "offboard/preflight.py",
     "return self.value >= self.limit if self.low else self.value <= self.limit",
     "return self.value >= self.limit if self.low else self.value < self.limit"),
    ("CheckRow.ok: floor and ceiling swapped", "preflight", "offboard/preflight.py",
     "return self.value >= self.limit if self.low else self.value <= self.limit",
     "return self.value <= self.limit if self.low else self.value >= self.limit"),
    ("FlightPlan.end_s without the hold", "preflight", "offboard/preflight.py",
     "return self.track.rest_s + self.hold_s", "return self.track.rest_s"),
    ("FlightPlan.takeoff_end_s after the settle", "preflight", "offboard/preflight.py",
     "return self.track_start_s - TAKEOFF_SETTLE_S", "return self.track_start_s"),
    ("default MPC_TILTMAX_AIR doubled", "preflight", "offboard/preflight.py",
     '"MPC_TILTMAX_AIR": 45.0,', '"MPC_TILTMAX_AIR": 90.0,'),
    ("default MPC_XY_VEL_MAX doubled", "preflight", "offboard/preflight.py",
     '"MPC_XY_VEL_MAX": 12.0,', '"MPC_XY_VEL_MAX": 24.0,'),
    ("default MPC_Z_VEL_MAX_UP doubled", "preflight", "offboard/preflight.py",
     '"MPC_Z_VEL_MAX_UP": 3.0,', '"MPC_Z_VEL_MAX_UP": 6.0,'),
    ("default MPC_Z_VEL_MAX_DN doubled", "preflight", "offboard/preflight.py",
     '"MPC_Z_VEL_MAX_DN": 1.5,', '"MPC_Z_VEL_MAX_DN": 3.0,'),
    ("default MC_YAWRATE_MAX doubled", "preflight", "offboard/preflight.py",
     '"MC_YAWRATE_MAX": 200.0,', '"MC_YAWRATE_MAX": 400.0,'),
    ("default MPC_THR_MAX doubled", "preflight", "offboard/preflight.py",
     '"MPC_THR_MAX": 1.0,', '"MPC_THR_MAX": 2.0,'),
    ("the check sampled at 10 Hz", "preflight", "offboard/preflight.py",
     "CHECK_RATE_HZ = 100.0", "CHECK_RATE_HZ = 10.0"),
    ("the app accepts an unsigned HEARTBEAT", "signing", "mavio/signing.py",
     "CLIENT_UNSIGNED_ALLOWED = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})",
     "CLIENT_UNSIGNED_ALLOWED = frozenset({mavlink2.MAVLINK_MSG_ID_RADIO_STATUS, "
     "mavlink2.MAVLINK_MSG_ID_HEARTBEAT})"),
    ("a new stream may be ten minutes old", "signing", "mavio/signing.py",
     "NEW_STREAM_WINDOW = 6_000_000", "NEW_STREAM_WINDOW = 60_000_000"),
    ("no margin after a stored timestamp", "signing", "mavio/signing.py",
     "STORED_MARGIN = int(SAVE_EVERY_S * 1e5) * 2", "STORED_MARGIN = 0"),
    ("a 49-bit timestamp limit", "signing", "mavio/signing.py",
     "TIMESTAMP_LIMIT = 1 << 48", "TIMESTAMP_LIMIT = 1 << 49"),
]


def phase_mutants(tree: Path) -> list[TableMutant]:
    """Each cell of offboard.app.PHASES (disarm, foreign_mode, armed_by_other) set to each other
    value its type allows: one mutant per cell and value."""
    import ast
    path = "offboard/app.py"
    text = (tree / path).read_text()
    lines = text.splitlines(keepends=True)
    values = {1: ("-", "fail", "landing"), 2: ("-", "fail"), 3: ("-", "fail")}
    fields = {1: "disarm", 2: "foreign_mode", 3: "armed_by_other"}
    out = []
    for node in ast.parse(text).body:
        target = getattr(node, "target", None) or (getattr(node, "targets", None) or [None])[0]
        if not (isinstance(target, ast.Name) and target.id == "PHASES"):
            continue
        assert isinstance(node.value, ast.Dict)
        for key, call in zip(node.value.keys, node.value.values):
            assert isinstance(key, ast.Constant) and isinstance(call, ast.Call)
            row = lines[call.lineno - 1]
            assert call.end_lineno == call.lineno, f"PHASES[{key.value!r}] spans lines"
            for i in (1, 2, 3):
                arg = call.args[i]
                assert isinstance(arg, ast.Constant)
                for value in values[i]:
                    if value == arg.value:
                        continue
                    new_row = (row[:arg.col_offset] + repr(value).replace("'", '"')
                               + row[arg.end_col_offset:])
                    out.append(TableMutant(
                        f"PHASES[{key.value!r}].{fields[i]} = {value!r}", path,
                        row.rstrip("\n"), new_row.rstrip("\n"), "app"))
    return out


@dataclass
class Mutant:
    name: str
    path: str
    function: str
    line: int
    before: str
    after: str
    message: bool  #: a string literal in message text: counted, not run
    status: str = "not run"
    diff: str = ""


# -- the mutants in scope --------------------------------------------------------------------------


def _in_scope(rules: dict[str, str | None], qualname: str, line_text: str) -> bool:
    for pattern, lines in rules.items():
        if fnmatch.fnmatchcase(qualname, pattern) or (pattern == "*"):
            return lines is None or re.search(lines, line_text) is not None
    return False


def scope_mutants(tree: Path, scopes: list[str]) -> list[Mutant]:
    """Every mutant mutmut makes in the scope's functions, named as mutmut names them (the n-th
    mutation of a function is ``module.mangled__mutmut_n``), with its line and whether it only
    changes message text."""
    import libcst as cst
    from libcst.metadata import MetadataWrapper, ParentNodeProvider, PositionProvider
    from mutmut.mutation.file_mutation import MutationVisitor
    from mutmut.mutation.mutators import mutation_operators
    from mutmut.mutation.pragma_handling import get_ignored_lines
    from mutmut.mutation.trampoline_templates import mangle_function_name

    out: list[Mutant] = []
    cwd = os.getcwd()
    os.chdir(tree)  # mutmut reads its config from the tree's pyproject.toml
    try:
        for scope in scopes:
            path, rules = SCOPE[scope]
            code = (tree / path).read_text()
            lines = code.splitlines()
            wrapper = MetadataWrapper(cst.parse_module(code))
            visitor = MutationVisitor(mutation_operators,
                                      get_ignored_lines(path, code, wrapper, None), None)
            wrapper.visit(visitor)
            pos = wrapper.resolve(PositionProvider)
            parent = wrapper.resolve(ParentNodeProvider)
            owner: dict[cst.CSTNode, tuple[str, str]] = {}  # function node -> (mangled, qualname)
            for stmt in wrapper.module.body:
                if isinstance(stmt, cst.FunctionDef):
                    owner[stmt] = (mangle_function_name(name=stmt.name.value, class_name=None),
                                   stmt.name.value)
                elif isinstance(stmt, cst.ClassDef) and isinstance(stmt.body, cst.IndentedBlock):
                    for m in stmt.body.body:
                        if isinstance(m, cst.FunctionDef):
                            owner[m] = (mangle_function_name(name=m.name.value,
                                                             class_name=stmt.name.value),
                                        f"{stmt.name.value}.{m.name.value}")
            module = path[:-3].replace("/", ".")
            count: dict[cst.CSTNode, int] = {}
            for mu in visitor.mutations:
                fn = mu.contained_by_top_level_function
                if fn is None or fn not in owner:
                    continue
                count[fn] = count.get(fn, 0) + 1
                mangled, qualname = owner[fn]
                line = pos[mu.original_node].start.line
                if not _in_scope(rules, qualname, lines[line - 1]):
                    continue
                before = wrapper.module.code_for_node(mu.original_node)
                after = (wrapper.module.code_for_node(mu.mutated_node)
                         if isinstance(mu.mutated_node, cst.CSTNode) else "<removed>")
                out.append(Mutant(f"{module}.{mangled}__mutmut_{count[fn]}", path, qualname,
                                  line, " ".join(before.split()), " ".join(after.split()),
                                  _is_message(mu.original_node, parent)))
    finally:
        os.chdir(cwd)
    return out


def _is_message(node: object, parent: dict) -> bool:
    """A string literal inside the arguments of a message call (MESSAGE_CALLS)."""
    import libcst as cst
    if not isinstance(node, cst.SimpleString):
        return False
    n = node
    while n in parent:
        n = parent[n]
        if isinstance(n, cst.Call):
            f = n.func
            name = f.attr.value if isinstance(f, cst.Attribute) else getattr(f, "value", "")
            if name in MESSAGE_CALLS:
                return True
        if isinstance(n, (cst.SimpleStatementLine, cst.BaseCompoundStatement)):
            return False
    return False


# -- the environment -------------------------------------------------------------------------------


def export_tree(rev: str, dest: Path) -> None:
    """The committed tree at ``rev`` (nothing uncommitted), as a fresh clone has it."""
    dest.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", rev],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def requirements(tree: Path) -> list[str]:
    """The project's dependencies, the test extra without the interop clients (mavsdk), and the
    mutation extra: everything the curated tests import, but not the project itself."""
    project = tomllib.loads((tree / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    return [*project["dependencies"],
            *(r for r in extras["test"] if not r.lower().startswith("mavsdk")),
            *extras["mutation"]]


def make_venv(tree: Path, venv: Path) -> Path:
    python = venv / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", *requirements(tree)],
                       check=True)
    return python


def test_env(tree: Path, workdir: Path, extra_path: list[Path]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTEST_ADDOPTS",
                                                              "MUTANT_UNDER_TEST", "CI")}
    env.update({
        "PYTHONPATH": os.pathsep.join(str(p) for p in [*extra_path, HERE]),
        "PYTEST_ADDOPTS": "-p mutation_plugin",
        "PYTHONHASHSEED": "0",
        "MUTATION_SELECT": str(workdir / "select.json"),
        "MUTATION_DESELECT": str(workdir / "deselect.txt"),
        "MUTATION_DURATIONS": str(tree / "mutants" / "mutmut-stats.json"),
        "MUTATION_CHECK_IMPORTS": "1",
    })
    return env


def selection_args(tree: Path) -> list[str]:
    cfg = tomllib.loads((tree / "pyproject.toml").read_text())["tool"]["mutmut"]
    return list(cfg["pytest_add_cli_args_test_selection"])


# -- the run -----------------------------------------------------------------------------------------


def baseline(tree: Path, workdir: Path, python: Path) -> list[str]:
    """The curated tests on the unmutated tree; returns those that fail (deselected after)."""
    failures = workdir / "baseline-failures.txt"
    failures.unlink(missing_ok=True)
    env = test_env(tree, workdir, [tree])
    env["MUTATION_FAILURES_OUT"] = str(failures)
    env["MUTATION_DURATIONS"] = ""
    subprocess.run([str(python), "-m", "pytest", "-q", "-p", "no:cacheprovider",
                    *selection_args(tree)], cwd=tree, env=env, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return (sorted(set(failures.read_text().split())) if failures.exists() else [])


def run_mutmut(tree: Path, workdir: Path, python: Path, names: list[str],
               max_children: int, deselected: list[str]) -> float:
    """mutmut on ``names``. Its stats and clean runs stop on any failing test: a test that
    passed the baseline but fails there (one that depends on the machine's load) is
    deselected and mutmut started again, at most twice."""
    env = test_env(tree, workdir, [])
    t0 = time.monotonic()
    for _ in range(3):
        shutil.rmtree(tree / "mutants", ignore_errors=True)  # a fresh copy of the sources
        with open(workdir / "mutmut.log", "w") as log:
            subprocess.run([str(python.parent / "mutmut"), "run", "--max-children",
                            str(max_children), *names], cwd=tree, env=env, stdout=log,
                           stderr=subprocess.STDOUT)
        text = (workdir / "mutmut.log").read_text(errors="replace")
        if "failed to collect stats" not in text and "Failed to run clean test" not in text:
            break
        failed = sorted(set(re.findall(r"^FAILED (\S+)", text, re.M)) - set(deselected))
        if not failed:
            raise SystemExit(f"mutmut could not start; see {workdir / 'mutmut.log'}")
        print(f"deselected, failed in mutmut's unmutated run: {failed}", flush=True)
        deselected += failed
        (workdir / "deselect.txt").write_text("".join(d + "\n" for d in deselected))
    return time.monotonic() - t0


def mutmut_results(tree: Path, mutants: list[Mutant]) -> None:
    from mutmut.mutation.diff_apply import get_diff_for_mutant
    from mutmut.stats import status_by_exit_code
    codes: dict[str, int | None] = {}
    for path in {m.path for m in mutants}:
        meta = tree / "mutants" / (path + ".meta")
        if meta.exists():
            codes.update(json.loads(meta.read_text())["exit_code_by_key"])
    cwd = os.getcwd()
    os.chdir(tree)
    try:
        for m in mutants:
            if m.message:
                m.status = "message text"
                continue
            m.status = status_by_exit_code[codes.get(m.name)]
            if m.status not in ("killed",):
                m.diff = "\n".join(line for line in get_diff_for_mutant(m.name, path=m.path)
                                   .splitlines()[2:] if line[:1] in "+-")
    finally:
        os.chdir(cwd)


def run_table(tree: Path, workdir: Path, python: Path, table: list[TableMutant],
              timeout_s: float) -> None:
    """Each edit in a copy of the tree, the scope's tests with -x, the fastest first."""
    copy = workdir / "table-tree"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(tree, copy, ignore=shutil.ignore_patterns("mutants", ".git", "__pycache__"))
    env = test_env(tree, workdir, [copy])
    env["MUTATION_SELECT"] = ""
    env["MUTATION_CHECK_IMPORTS"] = "1"
    select = json.loads((workdir / "select.json").read_text())
    for t in table:
        f = copy / t.path
        text = f.read_text()
        if text.count(t.old) != 1:
            t.status = "stale (the line is not in the file once)"
            continue
        f.write_text(text.replace(t.old, t.new))
        patterns = next(v for k, v in select.items() if k.startswith(SCOPE[t.scope][0][:-3]
                                                                        .replace("/", ".")))
        # in TESTS' order, the fast unit tests first (pytest collects the files in this order,
        # and without mutmut's stats every test has the same duration)
        files = list(dict.fromkeys(p.split("::")[0] for p in patterns))
        env["MUTATION_PATTERNS"] = json.dumps(patterns)
        t0 = time.monotonic()
        try:
            rc = subprocess.run([str(python), "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                                 *files, *selection_args(tree)[len(_files(tree)):]],
                                cwd=copy, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, timeout=timeout_s).returncode
            t.status = {0: "survived", 5: "no tests"}.get(rc, "killed")
        except subprocess.TimeoutExpired:
            t.status = "timeout"
        t.seconds = time.monotonic() - t0
        f.write_text(text)


def _files(tree: Path) -> list[str]:
    """The leading file arguments of the test selection (the rest are options such as -k)."""
    out = []
    for a in selection_args(tree):
        if a.startswith("-"):
            break
        out.append(a)
    return out


# -- the report ----------------------------------------------------------------------------------


STATUSES = ("killed", "survived", "timeout", "no tests", "message text")


def report(mutants: list[Mutant], table: list[TableMutant], figures: dict[str, object]) -> str:
    lines = ["## Mutation run", ""]
    lines += [f"- {k}: {v}" for k, v in figures.items()]
    lines += ["", "| file | mutants | " + " | ".join(STATUSES) + " | other |",
              "|---|---|" + "---|" * (len(STATUSES) + 1)]
    for path in sorted({m.path for m in mutants}):
        ms = [m for m in mutants if m.path == path]
        counts = [sum(m.status == s for m in ms) for s in STATUSES]
        lines.append(f"| {path} | {len(ms)} | " + " | ".join(map(str, counts))
                     + f" | {len(ms) - sum(counts)} |")
    if table:
        counts = [sum(t.status == s for t in table) for s in STATUSES]
        lines.append(f"| table pass | {len(table)} | " + " | ".join(map(str, counts))
                     + f" | {len(table) - sum(counts)} |")
    lines += ["", "### Not killed", ""]
    for m in mutants:
        if m.status not in ("killed", "message text", "not run"):
            lines += [f"- `{m.name}` ({m.status}, {m.path}:{m.line}, {m.function})", "",
                      "  ```diff", *("  " + d for d in m.diff.splitlines()), "  ```"]
    for t in table:
        if t.status != "killed":
            lines += [f"- table: {t.name} ({t.status}, {t.path})", "", "  ```diff",
                      f"  - {t.old.strip()}", f"  + {t.new.strip()}", "  ```"]
    return "\n".join(lines) + "\n"


def what_is_tested(rev: str, tree: Path | None) -> str:
    """The commit exported (``rev`` resolved), or what the checkout ``tree`` holds: its commit
    and whether it has changes, or that it is no git checkout."""
    def git(where: Path, *argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["git", "-C", str(where), *argv], capture_output=True, text=True)

    if tree is None:
        return git(REPO, "rev-parse", rev).stdout.strip() or rev
    head = git(tree, "rev-parse", "HEAD")
    if head.returncode != 0 or git(tree, "rev-parse", "--show-toplevel").stdout.strip() != str(
            tree.resolve()):
        return f"the tree {tree} (not a git checkout)"
    dirty = git(tree, "status", "--porcelain", "--untracked-files=no").stdout.strip()
    return head.stdout.strip() + (" with uncommitted changes" if dirty else "")


def main() -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--scope", default="app,preflight,signing,endpoint",
                    help="comma-separated: app, preflight, signing, endpoint")
    ap.add_argument("--rev", default="HEAD", help="the commit to test (default HEAD)")
    ap.add_argument("--workdir", type=Path, help="where the tree, venv and reports go")
    ap.add_argument("--tree", type=Path, help="run in this checkout instead of an export")
    ap.add_argument("--python", type=Path, help="a Python with the dependencies and mutmut "
                    "(default: a venv made in --workdir)")
    ap.add_argument("--max-children", type=int, default=1, help="mutmut workers (default 1)")
    ap.add_argument("--only", action="append", default=[],
                    help="run only the mutants whose name matches this glob (repeatable)")
    ap.add_argument("--no-table", action="store_true", help="skip the table pass")
    ap.add_argument("--no-mutmut", action="store_true", help="only the table pass")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--table-timeout", type=float, default=600.0)
    ap.add_argument("--nice", type=int, default=10, help="niceness of the run (default 10)")
    ap.add_argument("--list", action="store_true", help="list the mutants in scope, run none")
    args = ap.parse_args()
    scopes = args.scope.split(",")
    unknown = set(scopes) - set(SCOPE)
    if unknown:
        ap.error(f"unknown scope {sorted(unknown)}")
    workdir = (args.workdir or Path(tempfile.mkdtemp(prefix="mutation-"))).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    tree = args.tree.resolve() if args.tree else workdir / "tree"
    if not args.tree and not tree.exists():
        export_tree(args.rev, tree)
    python = args.python or make_venv(tree, workdir / "venv")
    if not os.environ.get("MUTATION_BENCH_INNER"):
        os.environ["MUTATION_BENCH_COMMIT"] = what_is_tested(args.rev, args.tree)
    # always once through ``python`` (a venv's interpreter resolves to its base's binary, so
    # comparing executables cannot tell whether this one has the venv's packages)
    if not os.environ.get("MUTATION_BENCH_INNER"):
        os.environ["MUTATION_BENCH_INNER"] = "1"
        argv = [str(python), __file__, *sys.argv[1:], "--workdir", str(workdir), "--tree",
                str(tree), "--python", str(python)]
        os.execv(str(python), argv)
    os.nice(args.nice)
    t_start = time.monotonic()

    mutants = scope_mutants(tree, scopes)
    if args.only:
        mutants = [m for m in mutants if any(fnmatch.fnmatchcase(m.name, g) for g in args.only)]
    table = [t for t in phase_mutants(tree) + [TableMutant(n, p, o, w, s)
                                              for n, s, p, o, w in EDITS] if t.scope in scopes]
    if args.only:
        table = [t for t in table if any(fnmatch.fnmatchcase(t.name, g) for g in args.only)]
    if args.list:
        for m in mutants:
            print(f"{'msg ' if m.message else '    '}{m.name}  {m.path}:{m.line}  "
                  f"{m.before[:70]}  ->  {m.after[:70]}")
        for t in table:
            print(f"tbl {t.name}  {t.path}")
        print(f"{len(mutants)} mutants ({sum(m.message for m in mutants)} message text), "
              f"{len(table)} table mutants")
        return 0

    (workdir / "select.json").write_text(json.dumps(
        {SCOPE[s][0][:-3].replace("/", ".") + ".": TESTS[s] for s in SCOPE}, indent=1))
    deselected: list[str] = []
    if not args.skip_baseline:
        deselected = baseline(tree, workdir, Path(python))
        print(f"unmutated: {len(deselected)} failing test(s) deselected: {deselected}",
              flush=True)
    deselected += INCOMPATIBLE
    (workdir / "deselect.txt").write_text("".join(d + "\n" for d in deselected))
    runnable = [m.name for m in mutants if not m.message]
    mutmut_s = 0.0
    if runnable and not args.no_mutmut:
        print(f"mutmut: {len(runnable)} mutants ({workdir / 'mutmut.log'})", flush=True)
        mutmut_s = run_mutmut(tree, workdir, Path(python), runnable, args.max_children,
                              deselected)
        mutmut_results(tree, mutants)
    table_s = 0.0
    if table and not args.no_table:
        print(f"table pass: {len(table)} mutants", flush=True)
        t0 = time.monotonic()
        run_table(tree, workdir, Path(python), table, args.table_timeout)
        table_s = time.monotonic() - t0
    figures = {"commit": os.environ.get("MUTATION_BENCH_COMMIT") or args.rev,
               "scope": ",".join(scopes),
               "mutmut workers": args.max_children,
               "deselected (failing unmutated, or reading the source)":
                   ", ".join(deselected) or "none",
               "mutmut wall time": f"{mutmut_s / 60:.1f} min",
               "table pass wall time": f"{table_s / 60:.1f} min",
               "total wall time": f"{(time.monotonic() - t_start) / 60:.1f} min"}
    text = report(mutants, table, figures)
    (workdir / "report.md").write_text(text)
    (workdir / "report.json").write_text(json.dumps(
        {"figures": figures, "mutants": [asdict(m) for m in mutants],
         "table": [asdict(t) for t in table]}, indent=1))
    print(text)
    survivors = [m for m in mutants if m.status in ("survived", "timeout", "no tests")]
    return 1 if survivors or any(t.status == "survived" for t in table) else 0


if __name__ == "__main__":
    sys.exit(main())
