"""Run a campaign's cases on the local cores (a process pool) or on Dask distributed.

Cases go out in blocks, one controller each, flown together by the batch simulator
(campaign.batch); each chunk's results are appended to ``DIR/cases.jsonl`` (one line per case
and controller, flushed and synced) as it comes back, so a killed campaign loses at most the
chunks in flight, and a rerun skips what the file already holds. A case that breaks the code is
an error, kept apart from the results (fly_isolating). A case's result depends only on the
config and its index (its parameters and its world's seed are drawn from streams keyed by the
seed, their name and the index; and the blocks flown together are fixed by the config's chunk),
so every engine, worker count, order and resume gives the same results, bit for bit. Another
chunk gives the same results to rounding (a vectorized sum's last bit depends on the shapes it
runs on).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import json
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from pathlib import Path
from typing import Any

from campaign.cases import fly_many
from campaign.config import CampaignConfig, seed_sequence

CASES_FILE = "cases.jsonl"
CONFIG_FILE = "campaign.json"


#: the packages a flight runs (pyproject.toml's packages): their code is part of a campaign's
#: identity, with the distribution's version
FLIGHT_PACKAGES = ("campaign", "offboard", "mock_autopilot", "quadmodel", "trajectories",
                   "mavio")
DISTRIBUTION = "gslqi-offboard"


class ResumeError(RuntimeError):
    """DIR holds the results of another campaign config, or of other code (without force)."""


def code_identity() -> dict[str, Any]:
    """The code a campaign's flights run: the distribution's version (None when it is not
    installed), the SHA-256 of each .py and .toml file (vehicle and scenario files) of the
    packages that fly, by path, and one SHA-256 over them all."""
    files: dict[str, str] = {}
    for pkg in FLIGHT_PACKAGES:
        spec = importlib.util.find_spec(pkg)
        assert spec is not None and spec.submodule_search_locations is not None, pkg
        root = Path(next(iter(spec.submodule_search_locations)))
        for path in sorted(root.rglob("*")):
            if path.suffix in (".py", ".toml") and "__pycache__" not in path.parts:
                files[f"{pkg}/{path.relative_to(root).as_posix()}"] = hashlib.sha256(
                    path.read_bytes()).hexdigest()
    total = hashlib.sha256("".join(f"{k} {v}\n" for k, v in sorted(files.items()))
                           .encode("utf-8")).hexdigest()
    try:
        version: str | None = importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        version = None
    return {"version": version, "source_sha256": total, "files": files}


def code_differences(old: dict[str, Any] | None, new: dict[str, Any]) -> list[str]:
    """What differs between the code that flew a DIR's results and this code (empty: none)."""
    if old is None:
        return ["the code that flew them is not recorded (an older campaign.json)"]
    out = []
    if old["version"] != new["version"]:
        out.append(f"the package version ({old['version']} -> {new['version']})")
    a, b = old["files"], new["files"]
    for what, names in (("changed", [k for k in sorted(a.keys() & b.keys()) if a[k] != b[k]]),
                        ("added", sorted(b.keys() - a.keys())),
                        ("removed", sorted(a.keys() - b.keys()))):
        if names:
            more = f" and {len(names) - 8} more" if len(names) > 8 else ""
            out.append(f"{what} {', '.join(names[:8])}{more}")
    return out


def read_stamp(out: Path) -> dict[str, Any] | None:
    """``out/campaign.json``: the config, the code of the last run and every run into ``out``
    (version, source hash, forced and what differed, wall time, flights written); None when
    there is none. One written before the code was recorded holds the config alone."""
    path = out / CONFIG_FILE
    if not path.exists():
        return None
    data = json.loads(path.read_text("utf-8"))
    if "config" not in data:
        return {"config": data, "code": None, "runs": []}
    return data  # type: ignore[no-any-return]


def _write_stamp(out: Path, stamp: dict[str, Any]) -> None:
    tmp = out / (CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(stamp, indent=1, sort_keys=True) + "\n", "utf-8")
    os.replace(tmp, out / CONFIG_FILE)  # a kill leaves the old stamp or the new, whole


def case_seed(cfg: CampaignConfig, i: int) -> int:
    """The seed of case i's world (wind, estimate): its stream "world", independent of its
    parameter draws."""
    return int(seed_sequence(cfg.seed, "world", i).generate_state(1)[0])


def error_row(exc: Exception, note: str = "") -> dict[str, Any]:
    """What a case that broke the code records instead of metrics: an error, never a failure."""
    return {"error": f"{type(exc).__name__}: {exc}{note}",
            "traceback": "".join(traceback.format_exception(exc))}


def fly_isolating(fly: Callable[[list[int]], list[dict[str, Any]]], idx: list[int]
                  ) -> list[dict[str, Any]]:
    """``fly(idx)``, the results of the cases at ``idx`` flown together; a batch that raises
    (a bug: a bad flight is a result, not an exception) is split in halves, each flown again,
    down to the cases that raise alone. Those carry an error (error_row), the others what their
    smaller batch flew; a batch whose halves both fly makes each of its cases an error. A
    MemoryError belongs to no case: it propagates, as KeyboardInterrupt and SystemExit do."""
    try:
        return fly(idx)
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 -- find the cases at fault
        if len(idx) == 1:
            return [error_row(exc)]
        half = len(idx) // 2
        rows = fly_isolating(fly, idx[:half]) + fly_isolating(fly, idx[half:])
        if any("error" in r for r in rows):
            return rows
        return [error_row(exc, f" (raised by {len(idx)} cases flown together, by none of "
                               "their halves)") for _ in idx]


def run_chunk(cfg: CampaignConfig, case_ids: list[int], controller: str | None = None
              ) -> list[dict[str, Any]]:
    """Fly cases ``case_ids`` together with ``controller`` (None: each of the config's) on the
    batch simulator (top level: it travels to workers). A case that breaks the code is an
    error (fly_isolating finds it), not a result."""
    out = []
    params = [cfg.case_params(i) for i in case_ids]
    seeds = [case_seed(cfg, i) for i in case_ids]
    for ctl in [controller] if controller else cfg.controllers:
        def fly(idx: list[int], ctl: str = ctl) -> list[dict[str, Any]]:
            return fly_many([params[k] for k in idx], ctl, cfg.trajectory, cfg.duration_s,
                            [seeds[k] for k in idx], cfg.control_rate_hz)
        rows = fly_isolating(fly, list(range(len(case_ids))))
        out += [{"case": i, "controller": ctl, "params": p, **m}
                for i, p, m in zip(case_ids, params, rows)]
    return out


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def die_with_parent(parent: int | None) -> None:
    """A pool worker's initializer: the worker dies with the process that started it, so that
    no worker outlives a campaign killed by SIGKILL (which gives the pool no chance to stop
    them). On Linux the kernel sends it SIGKILL when its parent dies (prctl PR_SET_PDEATHSIG);
    elsewhere a daemon thread polls os.getppid() once a second. ``parent``: the pid the
    worker's parent must have (None: not checked); a parent that died before the call (the
    worker then has another) ends the worker at once."""
    if sys.platform.startswith("linux"):
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG)")
        if parent is not None and os.getppid() != parent:
            os._exit(1)
    else:
        if parent is None:
            parent = os.getppid()
        elif os.getppid() != parent:
            os._exit(1)
        threading.Thread(target=_watch_parent, args=(parent,), daemon=True,
                         name="die-with-parent").start()


def _pool_parent() -> int | None:
    """The pid a pool worker's parent has: this process's, unless the workers come from a
    forkserver (their parent is then the server, which exits when this process dies)."""
    return None if multiprocessing.get_start_method() == "forkserver" else os.getpid()


def read_done(path: Path) -> dict[tuple[int, str], dict[str, Any]]:
    """The results already in ``path`` (a torn last line, from a kill, is ignored)."""
    done: dict[tuple[int, str], dict[str, Any]] = {}
    if not path.exists():
        return done
    for line in path.read_text("utf-8").splitlines():
        try:
            r = json.loads(line)
            done[(int(r["case"]), str(r["controller"]))] = r
        except (ValueError, KeyError, TypeError):
            continue
    return done


def _chunks(ids: list[int], size: int) -> Iterator[list[int]]:
    for k in range(0, len(ids), size):
        yield ids[k:k + size]


def run_cases(cfg: CampaignConfig, out: Path, *, n: int | None = None,
              dask: str | None = None, workers: int | None = None,
              progress: Callable[[int, int], None] | None = None,
              force: bool = False) -> list[dict[str, Any]]:
    """Fly every case not yet in ``out/cases.jsonl``; returns all results, in case order, with
    this run's engine errors (rows with an ``error`` and no metrics) among them.

    A task is a block of cfg.chunk consecutive cases (fixed by the index) and one controller,
    flown together; a block not wholly done is flown again whole, and only what is missing is
    written, so a resumed campaign flies the batches a fresh one flies. An error is not
    written: a rerun flies its block again. ``out`` must hold this config's results, flown by
    this code (version and source, code_identity), or none: other code is refused unless
    ``force``, and the run records it (read_stamp)."""
    if n is not None and n != cfg.n:  # --n: the blocks are cut from these n cases
        cfg = replace(cfg, n=n)
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    config = json.loads(json.dumps(cfg.fingerprint()))
    code = code_identity()
    stamp = read_stamp(out)
    differs: list[str] = []
    if stamp is not None:
        if stamp["config"] != config:
            keys = sorted(k for k in stamp["config"].keys() | config.keys()
                          if stamp["config"].get(k) != config.get(k))
            raise ResumeError(f"{out} holds the results of another campaign (its {CONFIG_FILE} "
                              f"differs from this config in {', '.join(keys)}): give a new "
                              "--out")
        differs = code_differences(stamp["code"], code)
        if differs and not force:
            raise ResumeError(f"{out} holds results flown by other code: "
                              f"{'; '.join(differs)}. Give a new --out, or --force to add to "
                              "them anyway (recorded in results.json)")
    run: dict[str, Any] = {"version": code["version"], "source_sha256": code["source_sha256"],
                           "forced": bool(differs), "differs": differs, "wall_time_s": 0.0,
                           "flights": 0, "errors": 0}
    runs = [*(stamp["runs"] if stamp else []), run]

    def save() -> None:
        run["wall_time_s"] = time.perf_counter() - t0
        _write_stamp(out, {"config": config, "code": code, "runs": runs})

    save()
    path = out / CASES_FILE
    done = read_done(path)
    n_cases = cfg.n
    n_workers = workers or os.cpu_count() or 1
    blocks = list(_chunks(list(range(n_cases)), cfg.chunk))
    tasks = [(b, ctl) for ctl in cfg.controllers for b in blocks
             if any((i, ctl) not in done for i in b)]
    total = n_cases * len(cfg.controllers)
    errors: dict[tuple[int, str], dict[str, Any]] = {}
    with open(path, "a", encoding="utf-8") as f:
        if path.stat().st_size and not path.read_bytes().endswith(b"\n"):
            f.write("\n")  # end a line torn by a kill, so the next record starts clean
        def write(rows: list[dict[str, Any]]) -> None:
            for r in rows:
                key = (r["case"], r["controller"])
                if "error" in r:
                    errors.setdefault(key, r)
                elif key not in done:
                    done[key] = r
                    f.write(json.dumps(r) + "\n")
                    run["flights"] += 1
            f.flush()
            os.fsync(f.fileno())
            run["errors"] = len(errors)
            save()
            if progress is not None:
                progress(len(done) + len(errors), total)

        try:
            if tasks and dask is not None:
                _run_dask(cfg, tasks, dask, workers, write)
            elif tasks:
                # the workers die with this process, even by SIGKILL (die_with_parent)
                pool = ProcessPoolExecutor(max_workers=n_workers, initializer=die_with_parent,
                                           initargs=(_pool_parent(),))
                try:
                    futures = [pool.submit(run_chunk, cfg, c, ctl) for c, ctl in tasks]
                    for fut in as_completed(futures):
                        write(fut.result())
                finally:  # an interrupt or a dead worker: keep what was written, drop the queue
                    pool.shutdown(wait=True, cancel_futures=True)
        finally:
            save()
    got = {**errors, **done}
    return [got[(i, c)] for i in range(n_cases) for c in cfg.controllers if (i, c) in got]


def _run_dask(cfg: CampaignConfig, tasks: list[tuple[list[int], str]], address: str,
              workers: int | None, write: Callable[[list[dict[str, Any]]], None]) -> None:
    """The same chunks on a Dask cluster: ``local`` starts a LocalCluster of worker processes."""
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError:
        raise RuntimeError("--dask needs Dask distributed: pip install '.[campaign]'") from None
    cluster = None
    if address == "local":
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                               processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(address)
    try:
        futures = [client.submit(run_chunk, cfg, c, ctl, pure=False) for c, ctl in tasks]
        for fut in dask_completed(futures):
            write(fut.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
