"""Batch runs: the pipeline over every capture under a folder, on this machine's
cores or on a Dask distributed cluster.

``discover`` finds the captures (folders with a ``views.json``; it does not descend
into a capture, nor into hidden folders or the results folder). ``run_batch``
runs ``stages.reconstruct.run_reconstruct`` (which segments first where views have
images but no silhouettes) and, where the capture has a truth,
``stages.evaluate.run_evaluate`` on each (the truth its views.json names, else a
``truth.json`` beside it), writing per-dataset outputs under
RESULTS_DIR mirroring ROOT's layout::

    RESULTS_DIR/<dataset>/cloud.ply, superquadric.json   (from reconstruct)
    RESULTS_DIR/<dataset>/evaluation.json                  (where truth exists)
    RESULTS_DIR/<dataset>/run.json                         (status, hashes, times, warnings)
    RESULTS_DIR/<dataset>/error.log                        (only when it failed)
    RESULTS_DIR/summary.json, summary.csv, batch.json

Failure isolation: ``process_dataset`` never raises; a failure becomes a row with
status "failed", and the dataset's folder holds only ``error.log`` and
``run.json`` (stale results from an earlier run are not left beside an error).

Incremental: a dataset is skipped when its last run succeeded and the SHA-256 of
its inputs (views.json, every image and silhouette it names, truth.json) and of
the options (with the shapesil version) are unchanged; ``force`` reruns all.

Memory: rows are spooled to a file as they finish and summary.json/csv are
streamed from it; at most ``4 x jobs`` datasets are in flight; the parent keeps
only counters and the metric values the aggregate statistics need.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.errors import ShapesilError
from stages.formats.fileformats import (
    atomic_dir,
    atomic_path,
    check_not_input,
    check_output,
    clean_stale_temporaries,
    dumps,
    load_json,
    pid_alive,
    read_json,
    rel,
    write_json,
)
from stages.formats.viewset import truth_reference
from stages.stage_options import option

log = logging.getLogger("shapesil")

SUMMARY_FORMAT = "shapesil.batch_summary/1"
RUN_FORMAT = "shapesil.batch_run/1"
BATCH_FORMAT = "shapesil.batch/1"
DEFAULT_EVAL_CELLS = 100_000  # grid IoU cells per dataset: within 1.1e-3 of 2M cells on the bench scenes, ~3x faster than 250k

PARAM_NAMES = ("a1", "a2", "a3", "e1", "e2", "phi", "theta", "psi", "px", "py", "pz")
TIME_KEYS = ("load_or_segment", "carve", "fit", "refine", "quality", "evaluate", "total")
EVAL_KEYS = ("iou", "volume_fraction", "centre_error", "centre_error_relative", "rotation_error_deg")
FIT_KEYS = ("method", "cost", "cost_units", "iterations", "mean_view_iou", "worst_view_iou", "warnings")
CSV_COLUMNS = (["name", "status", "skipped", "error", "parts"] + list(PARAM_NAMES) + ["volume"]
               + [f"fit_{k}" for k in FIT_KEYS] + list(EVAL_KEYS) + [f"time_{k}" for k in TIME_KEYS]
               + ["output", "views", "truth", "log"])
AGGREGATE_KEYS = (("iou", "evaluation"), ("volume_fraction", "evaluation"), ("centre_error", "evaluation"),
                  ("centre_error_relative", "evaluation"), ("rotation_error_deg", "evaluation"),
                  ("mean_view_iou", "fit"), ("total", "times"), ("carve", "times"), ("fit", "times"),
                  ("refine", "times"), ("evaluate", "times"))

@dataclass
class BatchOptions:
    """What a batch run does for every dataset (hashed for the incremental check)."""

    SECTION = "batch"
    reconstruct: object = None        # stages.reconstruct.ReconstructOptions (None: its defaults)
    evaluate: bool = option(True, "Evaluate every dataset with a truth.json beside its views.json.")
    eval_cells: int = option(DEFAULT_EVAL_CELLS, "Grid cells for the evaluation's volumetric IoU.", min=1000,
                             max=100_000_000)

    def resolved(self):
        if self.reconstruct is None:
            from stages.reconstruct import ReconstructOptions

            return dataclasses.replace(self, reconstruct=ReconstructOptions())
        return self

    def to_dict(self):
        r = self.resolved()
        return {"reconstruct": dataclasses.asdict(r.reconstruct), "evaluate": r.evaluate, "eval_cells": r.eval_cells}


def options_hash(options):
    from stages import __version__

    text = json.dumps({"options": options.to_dict(), "shapesil": __version__}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


# --- discovery ----------------------------------------------------------------------------

@dataclass
class Dataset:
    name: str          # ROOT-relative folder, posix
    views: Path
    truth: Path | None


def discover(root, results_dir=None):
    """Every capture under ``root``: folders with a views.json, sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise ShapesilError(f"{root}: no such folder")
    skip = Path(results_dir).resolve() if results_dir is not None else None
    found = []
    seen = set()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):  # datasets may be symlinked in
        here = Path(dirpath)
        real = here.resolve()
        if (skip is not None and real == skip) or real in seen:  # the results, or a symlink cycle
            dirnames[:] = []
            continue
        seen.add(real)
        if "views.json" in filenames:
            name = here.relative_to(root).as_posix()
            if name == ".":
                name = root.resolve().name
            found.append(Dataset(name, here / "views.json", truth_reference(here / "views.json")))
            dirnames[:] = []  # a capture's own subfolders (images/, silhouettes/) are not captures
            continue
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
    found.sort(key=lambda d: d.name)
    return found


# --- hashing ------------------------------------------------------------------------------------

def _hash_file(h, path):
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except OSError:
        h.update(b"<missing>")


def inputs_hash(views_path, truth_path=None):
    """SHA-256 over views.json, every image / silhouette it names, and truth.json."""
    from stages.formats.fileformats import resolve

    h = hashlib.sha256()
    views_path = Path(views_path)
    _hash_file(h, views_path)
    try:
        doc = json.loads(views_path.read_text(encoding="utf-8"))
        refs = [(v.get(k) if isinstance(v, dict) else None) for v in doc.get("views", []) for k in ("image", "silhouette")]
    except (OSError, ValueError, AttributeError):
        refs = []
    for ref in refs:
        h.update(b"\0" + str(ref).encode())
        if isinstance(ref, str):
            _hash_file(h, resolve(views_path, ref))
    h.update(b"\0truth\0")
    if truth_path is not None:
        _hash_file(h, truth_path)
    return h.hexdigest()


# --- one dataset --------------------------------------------------------------------------------

def _rowify(name, status, out_rel, views_rel, truth_rel, doc=None, evaluation=None, times=None, error=None, log_rel=None):
    row = {"name": name, "status": status, "skipped": False, "error": error, "output": out_rel,
           "views": views_rel, "truth": truth_rel, "log": log_rel, "parts": None, "params": None, "volume": None,
           "fit": None, "times": times or {}, "evaluation": None}
    if doc is not None:
        fit = doc.get("fit") or {}
        quality = doc.get("quality") or {}
        parts = doc["parts"]
        row["parts"] = len(parts)  # the params columns are the largest part's (all parts: the output file)
        largest = max(parts, key=lambda p: p.get("volume", 0.0))
        row["params"] = {k: float(v) for k, v in largest["params"].items()}
        row["volume"] = float(doc.get("volume", 0.0))
        row["fit"] = {"method": fit.get("method"), "cost": fit.get("cost"), "cost_units": fit.get("cost_units"),
                      "iterations": fit.get("iterations"), "mean_view_iou": quality.get("mean_view_iou"),
                      "worst_view_iou": quality.get("worst_view_iou"), "warnings": len(fit.get("warnings") or [])}
    if evaluation is not None:
        ev = {k: evaluation.get(k) for k in EVAL_KEYS[:4]}
        ev["rotation_error_deg"] = (evaluation.get("parameters") or {}).get("rotation_error_deg")
        row["evaluation"] = ev
    return row


def process_dataset(task):
    """Run one dataset; never raises. ``task`` is a dict (picklable, for any executor):
    name, views, truth, out_dir, results_dir, options (BatchOptions), options_hash, force.
    Returns the summary row (dict)."""
    t_start = time.perf_counter()
    name = task["name"]
    results = Path(task["results_dir"])
    out_dir = Path(task["out_dir"])
    views = Path(task["views"])
    truth = Path(task["truth"]) if task.get("truth") else None
    out_rel = rel(out_dir, results)
    views_rel = rel(views, results)
    truth_rel = rel(truth, results) if truth else None
    options = task["options"]
    try:
        in_hash = inputs_hash(views, truth)
        prev = out_dir / "run.json"
        if not task.get("force") and prev.is_file() and (out_dir / "superquadric.json").is_file():
            try:
                rec = load_json(prev)
            except ShapesilError:
                rec = {}
            if (isinstance(rec, dict) and rec.get("status") == "ok" and rec.get("inputs_sha256") == in_hash
                    and rec.get("options_sha256") == task["options_hash"] and isinstance(rec.get("row"), dict)):
                row = dict(rec["row"])
                row["skipped"] = True
                return row
        from stages.reconstruct import run_reconstruct

        opts = options.resolved()
        # a dataset's folder is the batch's: its reconstruct may replace what the batch wrote there
        doc = run_reconstruct(views, out_dir, opts.reconstruct, overwrite=True, replaces=("batch",))
        times = {k: float(v) for k, v in ((doc.get("fit") or {}).get("time_s") or {}).items() if isinstance(v, (int, float))}
        evaluation = None
        if truth is not None and opts.evaluate:
            from stages.evaluate import run_evaluate

            t0 = time.perf_counter()
            evaluation = run_evaluate(out_dir / "superquadric.json", truth, cells=opts.eval_cells)
            evaluation["superquadric"] = "superquadric.json"
            evaluation["truth"] = rel(truth, out_dir)
            times["evaluate"] = time.perf_counter() - t0
        times["total"] = time.perf_counter() - t_start
        row = _rowify(name, "ok", out_rel, views_rel, truth_rel, doc, evaluation, times)
        with atomic_dir(out_dir, overwrite=True, command="batch", replaces=("reconstruct",)) as tmp:  # also drops an old error.log
            if evaluation is not None:
                write_json(tmp / "evaluation.json", evaluation)
            write_json(tmp / "run.json", {"format": RUN_FORMAT, "status": "ok", "inputs_sha256": in_hash,
                                          "options_sha256": task["options_hash"], "views": rel(views, out_dir),
                                          "truth": rel(truth, out_dir) if truth else None,
                                          "warnings": (doc.get("fit") or {}).get("warnings") or [], "row": row})
        return row
    except BaseException as exc:  # isolate every failure, including bugs, from the other datasets
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise
        message = str(exc) if isinstance(exc, ShapesilError) else f"internal error: {type(exc).__name__}: {exc}"
        message = message.strip().splitlines()[0] if message.strip() else type(exc).__name__
        times = {"total": time.perf_counter() - t_start}
        row = _rowify(name, "failed", out_rel, views_rel, truth_rel, times=times, error=message,
                      log_rel=rel(out_dir / "error.log", results))
        try:  # the dataset's folder then holds only the error: no stale results beside it
            with atomic_dir(out_dir, overwrite=True, command="batch", prune="shapesil", replaces=("reconstruct",)) as tmp:
                (tmp / "error.log").write_text(
                    f"dataset: {name}\nviews: {views}\nerror: {message}\n\n" + traceback.format_exc(), encoding="utf-8")
                write_json(tmp / "run.json", {"format": RUN_FORMAT, "status": "failed", "error": message,
                                              "views": rel(views, out_dir), "row": row})
        except Exception as write_exc:  # the results folder itself is unwritable: still report the row
            row["error"] = f"{message} (and the error log could not be written: {write_exc})"
            row["log"] = None
        return row


# --- executors --------------------------------------------------------------------------------

def _worker_init(parent_pid=None):
    """In each pool worker: one OpenCV thread (the pool is the parallelism), stage
    warnings kept out of the parent's progress bar (they go to run.json), and an end
    tied to the batch process: if it dies, even by SIGKILL, the worker exits within
    half a second instead of writing results nobody waits for."""
    import cv2

    cv2.setNumThreads(1)
    logging.getLogger("shapesil").setLevel(logging.ERROR)
    if parent_pid:
        _exit_with(parent_pid)


def _exit_with(pid, period=0.5):
    import signal
    import threading

    try:  # Linux: the kernel kills us when our parent (the fork server) goes
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while True:
            time.sleep(period)
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:
                pass

    threading.Thread(target=watch, name="shapesil-batch-watchdog", daemon=True).start()


# One BLAS / OpenMP thread per worker: the pool is the parallelism, and OpenBLAS's
# own threads on these small problems made a dataset 1.7x slower even with one job.
WORKER_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def process_context():
    """Workers from a fork server that has the pipeline imported: they start warm
    (no ~1 s of imports each) and never inherit this process's threads (forking a
    process that has run OpenCV's thread pool can deadlock the child). Sets the
    WORKER_ENV variables to 1 unless the user set them."""
    import multiprocessing as mp

    for var in WORKER_ENV:  # before the server starts: its numpy must load with one BLAS thread
        os.environ.setdefault(var, "1")
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["stages.reconstruct", "stages.evaluate", "stages.batch"])
        return ctx
    return mp.get_context("spawn")


def _run_pool(tasks, jobs, on_row, work=None):
    """Run ``tasks`` in worker processes, calling ``on_row`` with each result.

    A worker that dies (killed, out of memory, a segfault) breaks the pool and every
    dataset in flight with it. Only the dataset it was running should fail: the ones
    that were merely waiting are queued again, and the ones that may have been
    running are rerun one at a time in a pool of their own, so the one that kills its
    worker is found and fails alone. ``work`` (default ``process_dataset``) runs one task.
    """
    from collections import deque
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    work = work or process_dataset
    tasks = iter(tasks)
    again = deque()   # waiting datasets caught in a break: run them again
    breaks = {}       # dataset name -> breaks it was caught in
    pending = {}
    ctx = process_context()
    parent = os.getpid()

    def new_pool(n):
        return ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_worker_init, initargs=(parent,))

    def isolated(task):
        solo = new_pool(1)
        try:
            return solo.submit(work, task).result()
        except BrokenProcessPool as exc:
            return _crashed_row(task, f"the worker process died on this dataset (killed, out of memory or crashed: {exc})")
        finally:
            solo.shutdown(wait=True, cancel_futures=True)

    pool = new_pool(jobs)
    try:
        def fill():
            while len(pending) < 4 * jobs:
                task = again.popleft() if again else next(tasks, None)
                if task is None:
                    return
                pending[pool.submit(work, task)] = task

        fill()
        started = set()
        while pending:
            done, _ = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
            started |= {f for f in pending if f.running()}
            broken = []
            for fut in done:
                task = pending.pop(fut)
                try:
                    on_row(fut.result())
                except BrokenProcessPool:
                    broken.append((fut, task))
            if broken:
                caught = broken + [(f, pending[f]) for f in pending]
                pending.clear()
                pool.shutdown(wait=False, cancel_futures=True)
                suspects = []
                for fut, task in caught:
                    breaks[task["name"]] = breaks.get(task["name"], 0) + 1
                    (suspects if fut in started or breaks[task["name"]] > 1 else again).append(task)
                started = set()
                for task in suspects:
                    on_row(isolated(task))
                pool = new_pool(jobs)
            fill()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def connect_dask(scheduler):
    """A client of the Dask scheduler at ``scheduler`` (before anything is written)."""
    try:
        from distributed import Client
    except ImportError:
        raise ShapesilError("--scheduler needs Dask distributed: pip install 'shapesil[dask]'") from None
    try:
        return Client(scheduler, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ShapesilError(f"{scheduler}: cannot connect to the Dask scheduler ({exc})") from None


def _run_dask(tasks, client, on_row, jobs):
    from distributed import as_completed

    try:
        workers = max(1, sum(client.nthreads().values()))
        limit = 4 * max(workers, jobs or 1)
        tasks = iter(tasks)
        inflight = {}

        def submit(task):
            fut = client.submit(process_dataset, task, pure=False, key=f"shapesil-{task['name']}-{time.time_ns()}")
            inflight[fut.key] = task
            return fut

        first = [submit(t) for t, _ in zip(tasks, range(limit))]
        if not first:
            return
        seq = as_completed(first, loop=client.loop)
        for fut in seq:
            task = inflight.pop(fut.key)
            try:
                row = fut.result()
            except Exception as exc:  # the worker died, or the task could not be run there
                row = _crashed_row(task, exc)
            fut.release()
            on_row(row)
            nxt = next(tasks, None)
            if nxt is not None:
                seq.add(submit(nxt))
    finally:
        client.close()


def _crashed_row(task, exc):
    results = Path(task["results_dir"])
    return _rowify(task["name"], "failed", rel(task["out_dir"], results), rel(task["views"], results),
                   rel(task["truth"], results) if task.get("truth") else None, times={},
                   error=f"worker failed: {type(exc).__name__}: {exc}" if not isinstance(exc, str) else exc)


# --- summary --------------------------------------------------------------------------------------

def _csv_line(row):
    fit = row.get("fit") or {}
    ev = row.get("evaluation") or {}
    p = row.get("params") or {}
    t = row.get("times") or {}
    values = ([row["name"], row["status"], bool(row.get("skipped")), row.get("error") or "", row.get("parts")]
              + [p.get(k) for k in PARAM_NAMES] + [row.get("volume")] + [fit.get(k) for k in FIT_KEYS]
              + [ev.get(k) for k in EVAL_KEYS] + [t.get(k) for k in TIME_KEYS]
              + [row.get("output"), row.get("views"), row.get("truth"), row.get("log")])
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(["" if v is None else (f"{v:.10g}" if isinstance(v, float) else
                                                                         csv_text(v)) for v in values])
    return buf.getvalue()


def csv_text(v):
    """A text cell a spreadsheet will not run: one that starts with = + - @ (or a tab or
    carriage return) gets a leading apostrophe, the usual guard against formula injection."""
    if isinstance(v, str) and v[:1] in ("=", "+", "-", "@", "\t", "\r"):
        return "'" + v
    return v


def aggregate(values):
    """{metric: {n, mean, median, min, max, p90}} over lists of numbers."""
    out = {}
    for k, v in values.items():
        v = np.asarray([x for x in v if x is not None and math.isfinite(x)], float)
        if len(v):
            out[k] = {"n": int(len(v)), "mean": float(v.mean()), "median": float(np.median(v)),
                      "min": float(v.min()), "max": float(v.max()), "p90": float(np.percentile(v, 90))}
    return out


def read_summary(path):
    """Read and check a summary.json (format and stages/formats/schemas/batch_summary.schema.json)."""
    return read_json(path, "batch_summary")


# --- the run ---------------------------------------------------------------------------------------

@dataclass
class BatchResult:
    counts: dict
    aggregate: dict
    summary_json: Path
    summary_csv: Path
    failed: list = field(default_factory=list)   # (name, error, log)
    wall_s: float = 0.0
    processed: int = 0

    @property
    def rate(self):
        return self.processed / self.wall_s if self.wall_s > 0 else 0.0


def _check_results_dir(results_dir, overwrite):
    results_dir = Path(results_dir)
    if results_dir.exists() and not results_dir.is_dir():
        raise ShapesilError(f"{results_dir}: exists and is not a folder")
    if results_dir.is_dir() and any(results_dir.iterdir()) and not (results_dir / "batch.json").is_file():
        if not overwrite:
            raise ShapesilError(f"{results_dir}: already exists and is not a shapesil batch results folder "
                                "(use --overwrite to write into it)")


def run_batch(root, results_dir, options=None, jobs=None, scheduler=None, force=False, overwrite=False, progress=None):
    """Run every capture under ``root``; returns a BatchResult.

    ``progress(row, done, total)`` is called once with ``row=None, done=0`` when the
    datasets are found, then after each dataset (in the parent).
    """
    root = Path(root)
    results_dir = Path(results_dir)
    options = (options or BatchOptions()).resolved()
    jobs = jobs or os.cpu_count() or 1
    datasets = _check_batch_folders(root, results_dir, overwrite)
    client = connect_dask(scheduler) if scheduler else None  # unreachable: fail before writing anything
    created = _open_results_dir(results_dir, client)
    opt_hash = options_hash(options)
    opt_dict = options.to_dict()
    write_json(results_dir / "batch.json", {"format": BATCH_FORMAT, "root": str(root.resolve()), "options": opt_dict,
                                            "options_sha256": opt_hash, "datasets": len(datasets)})

    def tasks():
        for d in datasets:
            yield {"name": d.name, "views": str(d.views.resolve()), "truth": str(d.truth.resolve()) if d.truth else None,
                   "out_dir": str((results_dir / d.name).resolve()), "results_dir": str(results_dir.resolve()),
                   "options": options, "options_hash": opt_hash, "force": force}

    tally = _Tally(results_dir / f".summary.jsonl.tmp-{os.getpid()}-spool", len(datasets), progress)
    if progress:
        progress(None, 0, len(datasets))
    stage_log = logging.getLogger("shapesil")
    level = stage_log.level
    stage_log.setLevel(logging.ERROR)  # per-dataset warnings go to each run.json, not over the progress bar
    t0 = time.perf_counter()
    try:
        if client is not None:
            _run_dask(tasks(), client, tally.on_row, jobs)
        else:  # worker processes even for one job: single-threaded BLAS, and a crash stays in its dataset
            _run_pool(tasks(), jobs, tally.on_row)
    except BaseException:
        tally.spool.close()
        tally.spool_path.unlink(missing_ok=True)
        if tally.done == 0:  # nothing was run: leave nothing behind
            (results_dir / "batch.json").unlink(missing_ok=True)
            if created and not any(results_dir.iterdir()):
                results_dir.rmdir()
        raise
    finally:
        stage_log.setLevel(level)
    wall = time.perf_counter() - t0
    tally.spool.close()
    counts = tally.counts
    agg = aggregate(tally.metrics)
    summary_json, summary_csv = results_dir / "summary.json", results_dir / "summary.csv"
    try:
        _write_summaries(tally.spool_path, summary_json, summary_csv, root, opt_dict, counts, agg, wall, jobs,
                         scheduler)
    finally:
        tally.spool_path.unlink(missing_ok=True)
    processed = counts["total"] - counts["skipped"]
    return BatchResult(counts, agg, summary_json, summary_csv, tally.failed, wall, processed)


def _check_batch_folders(root, results_dir, overwrite):
    """The captures under ``root``, once ``results_dir`` is known to be a results folder a batch may write."""
    if root.is_dir() and results_dir.resolve() == root.resolve():
        raise ShapesilError(f"{results_dir}: is the folder this batch reads (ROOT); choose a results folder "
                            "outside it")
    datasets = discover(root, results_dir)
    if not datasets:
        raise ShapesilError(f"{root}: no captures found (folders with a views.json)")
    if (results_dir / "views.json").is_file() or any(results_dir.resolve() == d.views.parent.resolve() for d in datasets):
        raise ShapesilError(f"{results_dir}: is a capture folder; choose another results folder")
    # results inside ROOT would be read by the next batch over ROOT (its segmented copies are captures too)
    check_not_input(results_dir, input_folders=[root], folder=True)
    _check_results_dir(results_dir, overwrite)
    check_output(results_dir, True, folder=True, inputs=[root] + [d.views for d in datasets])
    return datasets


def _open_results_dir(results_dir, client):
    """Create ``results_dir`` (True if it was not there) and clear what killed runs left in it."""
    created = not results_dir.exists()
    try:
        results_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        if client is not None:
            client.close()
        raise ShapesilError(f"{results_dir}: cannot create the results folder ({exc.strerror or exc})") from None
    clean_stale_temporaries(results_dir)  # spools and half-written files of killed runs
    for stale in results_dir.glob(".summary-*.jsonl"):  # spools of shapesil before 0.2
        pid = stale.stem.rsplit("-", 1)[-1]
        if pid.isdigit() and not pid_alive(int(pid)):
            stale.unlink(missing_ok=True)
    return created


class _Tally:
    """The rows as they come back (in the parent): counts, metrics to aggregate, failures, the spool."""

    def __init__(self, spool_path, total, progress):
        self.counts = {"total": total, "ok": 0, "failed": 0, "skipped": 0}
        self.metrics = {k: [] for k, _ in AGGREGATE_KEYS}
        self.failed = []
        self.done = 0
        self.total = total
        self.progress = progress
        self.spool_path = spool_path
        self.spool = open(spool_path, "w", encoding="utf-8")

    def on_row(self, row):
        self.done += 1
        self.counts[row["status"]] += 1
        if row.get("skipped"):
            self.counts["skipped"] += 1
        if row["status"] == "failed":
            self.failed.append((row["name"], row.get("error"), row.get("log")))
        else:  # ok, run now or skipped (its stored row still describes the current result)
            for k, block in AGGREGATE_KEYS:
                v = (row.get(block) or {}).get(k)
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    self.metrics[k].append(float(v))
        self.spool.write(json.dumps(row, default=float) + "\n")
        if self.progress:
            self.progress(row, self.done, self.total)


def _write_summaries(spool_path, summary_json, summary_csv, root, opt_dict, counts, agg, wall, jobs, scheduler):
    """Stream the spooled rows (failures first, then by name) into summary.json and .csv."""
    order = []
    with open(spool_path, encoding="utf-8") as f:
        offset = 0
        for line in f:
            row = json.loads(line)
            order.append((row["status"] != "failed", row["name"], offset, len(line.encode())))
            offset += len(line.encode())
    order.sort()
    head = {"format": SUMMARY_FORMAT, "root": str(Path(root).resolve()), "options": opt_dict, "counts": counts,
            "run": {"wall_s": wall, "jobs": None if scheduler else jobs, "scheduler": scheduler,
                    "datasets_per_s": (counts["total"] - counts["skipped"]) / wall if wall > 0 else None},
            "aggregate": agg}
    head_text = dumps(head).rstrip()
    assert head_text.endswith("}")
    with open(spool_path, "rb") as src, atomic_path(summary_json) as tj, atomic_path(summary_csv) as tc:
        with open(tj, "w", encoding="utf-8") as fj, open(tc, "w", encoding="utf-8", newline="") as fc:
            fj.write(head_text[:-1].rstrip() + ',\n  "datasets": [')
            w = csv.writer(fc, lineterminator="\n")
            w.writerow(CSV_COLUMNS)
            for i, (_, _, off, n) in enumerate(order):
                src.seek(off)
                row = json.loads(src.read(n))
                fj.write(("\n    " if i == 0 else ",\n    ") + json.dumps(row, default=float, allow_nan=False))
                fc.write(_csv_line(row))
            fj.write("\n  ]\n}\n")
