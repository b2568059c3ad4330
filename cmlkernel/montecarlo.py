"""Monte Carlo sweeps and their consistency statistics.

A sweep runs one picklable *run function* over a list of :class:`Task` s -- a filter
variant name, a run index and the seed of that run -- and stores every outcome on disk, one
small ``.npz`` file per (variant, run index). Seeds derive from one master seed through
:class:`numpy.random.SeedSequence`, so every variant of run ``i`` gets the same seed (and
hence, in a simulation that draws its noise from streams spawned from that seed, the same
noise), and adding runs later keeps the seeds of the first ones.

Executors: the calling process (``workers=1``), a local process pool (``workers=K``) or a
Dask cluster (``scheduler="tcp://host:port"``, optional extra ``dask``, imported only then).
Each run executes with BLAS pinned to ``blas_threads`` threads, and the statistics are
formed in task order, so the numbers are identical whichever executor ran the runs.

The store makes sweeps resumable: runs already on disk are loaded, not recomputed; an
interrupted sweep (Ctrl-C) keeps every finished run. A run that raises is recorded with its
seed and error, and the sweep goes on.

The statistics (:func:`variant_statistics`) are those of Bar-Shalom et al. (2001, sections
5.4 and 11.2) as used for SLAM by Bailey et al. (2006) and Huang et al. (2008, 2010): the
normalized estimation error squared averaged over runs (ANEES) with its two-sided
chi-square bounds, the normalized innovation squared of every update, RMS errors next to
the filter's own standard deviations. This module knows no simulator: the run function
returns the per-run arrays described in :data:`RUN_ARRAYS`.
"""

from __future__ import annotations

import io
import json
import logging
import math
import multiprocessing
import re
import signal
import time
import traceback
import uuid
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel.consistency import anees_bounds, chi2_bound, mean_chi2_bounds
from cmlkernel.errors import CmlError, ConfigError, DataFormatError
from cmlkernel.outputs import atomic_write

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

#: The arrays a run function returns for :func:`variant_statistics` (``K + 1`` steps,
#: step 0 the start; NaN where a value is undefined, e.g. a singular covariance):
RUN_ARRAYS: dict[str, str] = {
    "robot_nees": "(K+1,) NEES of the robot pose, 3 dof (heading error wrapped)",
    "position_nees": "(K+1,) NEES of the robot position, 2 dof",
    "landmark_nees": "(K+1,) mean over the mapped landmarks of their 2-dof NEES",
    "landmark_count": "(K+1,) number of mapped landmarks in that mean",
    "error": "(K+1, 3) estimate minus truth: x, y (m), heading (rad, wrapped)",
    "cov_diag": "(K+1, 3) diagonal of the robot covariance (m^2, m^2, rad^2)",
    "nis": "(U, 3) one row per update: step, NIS, degrees of freedom",
    "association": "(A,) association outcome counts, named by association_names",
    "association_names": "(A,) names of those counts (strings)",
    "step_ms": "(K,) optional: wall time of each filter step (ms)",
    "peak_rss_mb": "() optional: peak resident memory of the process after the run (MB)",
    "ate_rmse_m": "() optional: RMS position error over the run (m)",
}

_STORE_FORMAT = 1
_VARIANT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_+.-]*$")


# ---- tasks and seeds -------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """One run of a sweep: filter ``variant`` (a name the run function understands), run
    ``index`` (0-based) and the run's ``seed``."""

    variant: str
    index: int
    seed: int

    @property
    def key(self) -> str:
        return f"{self.variant}/run_{self.index:05d}"


def derive_seeds(master_seed: int, runs: int) -> list[int]:
    """``runs`` independent 63-bit seeds from ``master_seed``.

    Seed ``i`` is drawn from the ``i``-th child of ``SeedSequence(master_seed)``, so it does
    not depend on ``runs``: extending a sweep keeps the seeds of its first runs.
    """
    if runs < 0:
        raise ConfigError(f"must be >= 0, got {runs}", "runs")
    children = np.random.SeedSequence(int(master_seed)).spawn(runs)
    return [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)) for c in children]


def make_tasks(variants: Sequence[str], runs: int, master_seed: int) -> list[Task]:
    """Tasks of ``runs`` runs of every variant, run index major (the variants of one run
    are next to each other, so a partial sweep compares them on the same runs)."""
    if not variants:
        raise ConfigError("at least one variant is needed", "variants")
    for v in variants:
        if not _VARIANT_NAME.match(v):
            raise ConfigError(f"variant name {v!r} must be letters, digits, '_', '+', '.', '-'",
                              "variants")
    if len(set(variants)) != len(variants):
        raise ConfigError(f"variants repeat: {', '.join(variants)}", "variants")
    seeds = derive_seeds(master_seed, runs)
    return [Task(v, i, s) for i, s in enumerate(seeds) for v in variants]


# ---- outcomes and the store ---------------------------------------------------------------
@dataclass
class RunOutcome:
    """What one task produced: ``values`` (arrays by name) or ``error`` (with the
    traceback), the run's wall time in seconds, and whether it was loaded from the store."""

    task: Task
    values: dict[str, np.ndarray] | None
    error: str | None = None
    traceback: str | None = None
    elapsed_s: float = 0.0
    cached: bool = False

    @property
    def ok(self) -> bool:
        return self.error is None


class ResultStore:
    """Per-run results under ``directory``: ``<variant>/run_<index>.npz`` for finished runs,
    ``<variant>/run_<index>.error.json`` for failed ones, and ``sweep.json`` holding the
    ``fingerprint`` of the sweep that owns the folder.

    Args:
        directory: the folder (created).
        fingerprint: plain data identifying what is computed (scenario, options). A folder
            written with another fingerprint is refused (:class:`ConfigError`), so results
            of a different experiment are never mixed in.
    """

    def __init__(self, directory: str | Path, fingerprint: Mapping[str, Any] | None = None):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.fingerprint = json.loads(json.dumps(dict(fingerprint or {}), sort_keys=True,
                                                 default=str))
        manifest = self.directory / "sweep.json"
        if manifest.exists():
            try:
                old = json.loads(manifest.read_text())
            except json.JSONDecodeError as e:
                raise DataFormatError(f"unreadable sweep manifest: {e.msg}", str(manifest),
                                      e.lineno) from None
            if old.get("fingerprint") != self.fingerprint:
                raise ConfigError(
                    f"{self.directory} holds runs of a different sweep (scenario, seed or "
                    "options differ); use another output folder or start afresh", "out",
                    str(manifest))
        else:
            atomic_write(manifest, json.dumps(
                {"format": _STORE_FORMAT, "fingerprint": self.fingerprint}, indent=2) + "\n")

    def path(self, task: Task) -> Path:
        return self.directory / task.variant / f"run_{task.index:05d}.npz"

    def error_path(self, task: Task) -> Path:
        return self.directory / task.variant / f"run_{task.index:05d}.error.json"

    def load(self, task: Task) -> RunOutcome | None:
        """The stored outcome of ``task``, or None if it has not run (or ran with another
        seed, which only a different sweep can have produced)."""
        p = self.path(task)
        if p.exists():
            try:
                with np.load(p, allow_pickle=False) as z:
                    values = {k: z[k] for k in z.files}
            except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
                log.warning("ignoring unreadable run file %s (%s)", p, e)
                return None
            meta = values.pop("__meta__", None)
            info = json.loads(str(meta)) if meta is not None else {}
            if info.get("seed") != task.seed:
                return None
            return RunOutcome(task, values, elapsed_s=float(info.get("elapsed_s", 0.0)),
                              cached=True)
        err = self.error_path(task)
        if err.exists():
            info = json.loads(err.read_text())
            if info.get("seed") != task.seed:
                return None
            return RunOutcome(task, None, info.get("error", "unknown error"),
                              info.get("traceback"), float(info.get("elapsed_s", 0.0)),
                              cached=True)
        return None

    def save(self, outcome: RunOutcome) -> None:
        """Store an outcome atomically (a temporary file renamed into place)."""
        t = outcome.task
        meta = {"variant": t.variant, "index": t.index, "seed": t.seed,
                "elapsed_s": outcome.elapsed_s}
        if outcome.ok:
            buf = io.BytesIO()
            # no pickles, as load() reads them (allow_pickle given by name, so a run's
            # arrays cannot supply it)
            np.savez(buf, allow_pickle=False, __meta__=np.array(json.dumps(meta)),
                     **(outcome.values or {}))
            atomic_write(self.path(t), buf.getvalue())
            self.error_path(t).unlink(missing_ok=True)
        else:
            meta.update(error=outcome.error, traceback=outcome.traceback)
            atomic_write(self.error_path(t), json.dumps(meta, indent=2) + "\n")


# ---- executing runs --------------------------------------------------------------------------
RunFunction = Callable[[Task], Mapping[str, ArrayLike]]


def execute_task(fn: RunFunction, task: Task, blas_threads: int = 1) -> RunOutcome:
    """Run ``fn(task)`` with BLAS limited to ``blas_threads`` threads; an exception becomes
    a failed :class:`RunOutcome` carrying its message and traceback."""
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    with threadpool_limits(limits=blas_threads):
        try:
            raw = fn(task)
            values = {str(k): np.asarray(v) for k, v in raw.items()}
            if any(v.dtype == object for v in values.values()):
                raise TypeError("run function returned a non-numeric (object) array")
            return RunOutcome(task, values, elapsed_s=time.perf_counter() - t0)
        except Exception as e:  # noqa: BLE001 - a failed run is data, the sweep goes on
            return RunOutcome(task, None, f"{type(e).__name__}: {e}", traceback.format_exc(),
                              time.perf_counter() - t0)


def _worker_init(blas_threads: int) -> None:
    # the parent handles Ctrl-C and terminates the pool; workers must not die half-way
    # through writing a result back
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=blas_threads)


def _pool_call(args: tuple[RunFunction, Task, int]) -> RunOutcome:
    return execute_task(*args)


@dataclass(frozen=True)
class SweepConfig:
    """How a sweep executes.

    Attributes:
        workers: local worker processes; 1 runs in the calling process. Default 1.
        scheduler: address of a Dask scheduler (``tcp://host:port``); when given the runs
            go to that cluster and ``workers`` is ignored. Default None.
        blas_threads: BLAS/OpenMP threads per run (threadpoolctl). Default 1.
        progress: show a progress bar (tqdm: runs done, rate, time left). Default True.
        retry_failed: recompute runs stored as failed. Default False (they are reported).
        description: label of the progress bar.
    """

    workers: int = 1
    scheduler: str | None = None
    blas_threads: int = 1
    progress: bool = True
    retry_failed: bool = False
    description: str = "runs"

    def __post_init__(self) -> None:
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ConfigError(f"must be an integer >= 1, got {self.workers!r}", "workers")
        if not isinstance(self.blas_threads, int) or self.blas_threads < 1:
            raise ConfigError(f"must be an integer >= 1, got {self.blas_threads!r}",
                              "blas_threads")
        if self.scheduler is not None and not re.match(r"^[a-z]+://\S+$", self.scheduler):
            raise ConfigError(f"must look like tcp://HOST:PORT, got {self.scheduler!r}",
                              "scheduler")


@dataclass
class SweepResult:
    """The outcomes of a sweep, in task order, and how they were obtained."""

    tasks: list[Task]
    outcomes: list[RunOutcome]
    computed: int
    reused: int
    wall_s: float
    executor: str

    def variants(self) -> list[str]:
        return list(dict.fromkeys(t.variant for t in self.tasks))

    def successes(self, variant: str) -> list[RunOutcome]:
        """Finished runs of ``variant`` by run index."""
        return sorted((o for o in self.outcomes if o.task.variant == variant and o.ok),
                      key=lambda o: o.task.index)

    def failures(self, variant: str | None = None) -> list[RunOutcome]:
        return [o for o in self.outcomes if not o.ok
                and (variant is None or o.task.variant == variant)]

    def runs_per_minute(self) -> float:
        """Throughput of the runs computed in this call (NaN if none were)."""
        return 60.0 * self.computed / self.wall_s if self.computed and self.wall_s > 0 else math.nan


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C during a sweep; ``done`` of ``total`` runs are on disk (a KeyboardInterrupt,
    so callers that do not care stop as on any Ctrl-C)."""

    def __init__(self, done: int, total: int, directory: Path):
        super().__init__(f"interrupted: {done} of {total} runs are stored in {directory}; "
                         "run the same command again to resume")
        self.done = done
        self.total = total


def run_sweep(
    fn: RunFunction,
    tasks: Sequence[Task],
    store: ResultStore,
    config: SweepConfig | None = None,
    *,
    client: Any = None,
) -> SweepResult:
    """Run every task not already in ``store`` and return all outcomes in task order.

    Args:
        fn: picklable run function ``fn(task) -> {name: array}`` (a module-level function
            or an instance of a module-level class; for Dask, importable on the workers).
        tasks: the tasks (:func:`make_tasks`).
        store: where outcomes are kept; finished runs found there are not recomputed.
        config: executor options.
        client: an existing ``dask.distributed.Client`` to use instead of connecting to
            ``config.scheduler``.

    Returns:
        A :class:`SweepResult`.

    Raises:
        SweepInterrupted: on Ctrl-C (or SIGTERM), after stopping the workers; finished runs
            stay stored.
    """
    cfg = config or SweepConfig()
    t0 = time.perf_counter()
    tasks = list(tasks)
    outcomes: dict[Task, RunOutcome] = {}
    todo: list[Task] = []
    for t in tasks:
        o = store.load(t)
        if o is not None and (o.ok or not cfg.retry_failed):
            outcomes[t] = o
        else:
            todo.append(t)
    reused = len(outcomes)
    runner: Iterator[RunOutcome]
    if not todo:
        executor = "none (all runs stored)"
        runner = iter(())
    elif client is not None or cfg.scheduler is not None:
        executor = f"dask({cfg.scheduler or 'client'})"
        runner = _run_dask(fn, todo, cfg, client)
    elif cfg.workers > 1 and len(todo) > 1:
        executor = f"processes({cfg.workers})"
        runner = _run_pool(fn, todo, cfg)
    else:
        executor = "inline"
        runner = (execute_task(fn, t, cfg.blas_threads) for t in todo)
    bar = _progress_bar(cfg, len(tasks), reused)
    n_failed = 0
    previous_term = _term_as_interrupt()
    try:
        for o in runner:
            store.save(o)
            outcomes[o.task] = o
            if not o.ok:
                n_failed += 1
                log.warning("run %s (seed %d) failed: %s", o.task.key, o.task.seed, o.error)
            if bar is not None:
                bar.update(1)
                if n_failed:
                    bar.set_postfix(failed=n_failed)
    except KeyboardInterrupt:
        close = getattr(runner, "close", None)
        if close is not None:
            close()
        raise SweepInterrupted(len(outcomes), len(tasks), store.directory) from None
    finally:
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
        if bar is not None:
            bar.close()
    return SweepResult(tasks, [outcomes[t] for t in tasks], len(tasks) - reused, reused,
                       time.perf_counter() - t0, executor)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _term_as_interrupt() -> Any:
    """Treat SIGTERM like Ctrl-C while a sweep runs (so ``kill`` also stops the workers and
    keeps the finished runs); returns the previous handler, None off the main thread."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_interrupt)


def _progress_bar(cfg: SweepConfig, total: int, done: int) -> Any:
    if not cfg.progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, desc=cfg.description, unit="run", smoothing=0.1,
                dynamic_ncols=True)


def _run_pool(fn: RunFunction, tasks: list[Task], cfg: SweepConfig) -> Iterator[RunOutcome]:
    # "spawn": fresh interpreters, independent of whatever threads the parent runs
    ctx = multiprocessing.get_context("spawn")
    pool = ctx.Pool(min(cfg.workers, len(tasks)), initializer=_worker_init,
                    initargs=(cfg.blas_threads,))
    try:
        yield from pool.imap_unordered(_pool_call, [(fn, t, cfg.blas_threads) for t in tasks],
                                       chunksize=1)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def _run_dask(fn: RunFunction, tasks: list[Task], cfg: SweepConfig,
              client: Any) -> Iterator[RunOutcome]:
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise ConfigError("a Dask scheduler needs the optional extra: pip install "
                          "'cmlkernel[dask]'", "scheduler") from None
    own = client is None
    if own:
        try:
            # dask.distributed ships no annotations for Client and as_completed
            client = Client(cfg.scheduler, timeout="20s")  # type: ignore[no-untyped-call]
        except OSError as e:
            raise ConfigError(f"cannot reach the Dask scheduler: {e}", "scheduler") from None
    futures = {}
    token = uuid.uuid4().hex[:12]  # keys unique to this sweep on a shared scheduler
    try:
        for t in tasks:
            f = client.submit(execute_task, fn, t, cfg.blas_threads, pure=False,
                              key=f"cml-run-{token}-{t.variant}-{t.index}")
            futures[f.key] = (f, t)
        done = as_completed([f for f, _ in futures.values()])  # type: ignore[no-untyped-call]
        for f in done:
            _, t = futures[f.key]
            try:
                yield f.result()
            except Exception as e:  # noqa: BLE001 - a lost worker, a pickling error, ...
                yield RunOutcome(t, None, f"{type(e).__name__} on the cluster: {e}",
                                 traceback.format_exc())
    finally:
        pending = [f for f, _ in futures.values() if not f.done()]
        if pending:
            client.cancel(pending)
        if own:
            client.close()


# ---- statistics ------------------------------------------------------------------------------
def anees_bounds_for_counts(counts: ArrayLike, dof: int,
                            probability: float = 0.95) -> tuple[Array, Array]:
    """Per-step two-sided bounds of an ANEES averaged over ``counts[k]`` runs of a
    ``dof``-dof error: ``chi2.ppf((1 -+ p) / 2, n dof) / n`` (Bar-Shalom et al. 2001,
    section 5.4). NaN where the count is 0."""
    n = np.asarray(counts, dtype=float)
    lo, hi = mean_chi2_bounds(n * dof, n, probability)
    return np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)


def _stack(runs: Sequence[Mapping[str, np.ndarray]], key: str, width: int) -> Array:
    """Stack a per-step array of every run, NaN-padded to ``width`` steps."""
    first = np.asarray(runs[0][key], dtype=float)
    out = np.full((len(runs), width) + first.shape[1:], np.nan)
    for i, r in enumerate(runs):
        a = np.asarray(r[key], dtype=float)
        out[i, : a.shape[0]] = a
    return out


def _nanmean0(a: Array) -> Array:
    """Mean over axis 0 ignoring NaN, NaN (without a warning) where all are NaN."""
    n = np.sum(np.isfinite(a), axis=0)
    s = np.nansum(np.where(np.isfinite(a), a, np.nan), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def _run_means(N: Array) -> tuple[float, float]:
    """The mean over runs of each run's time-averaged NEES ``N`` ``(runs, steps)`` and its
    standard error from the spread of those per-run means.

    A consistent filter's grand mean is the dof to within about two standard errors,
    however strongly a run's errors persist over time. The per-step shares inside the
    bounds are not: an unobservable error (the global heading of a map built from an
    exactly known start) is set in the first steps and kept, so the ANEES of a few runs
    moves as one over the whole run and its share inside the bounds is nearly all or
    nothing for one set of seeds.
    """
    finite = np.isfinite(N)
    per_run = np.array([float(np.mean(r[f])) for r, f in zip(N, finite, strict=True)
                        if f.any()])
    if per_run.size == 0:
        return math.nan, math.nan
    se = float(np.std(per_run, ddof=1) / math.sqrt(per_run.size)) if per_run.size > 1 \
        else math.nan
    return float(np.mean(per_run)), se


def _share(values: Array, lo: Array, hi: Array) -> dict[str, float]:
    ok = np.isfinite(values) & np.isfinite(lo)
    if not ok.any():
        return {"inside": math.nan, "above": math.nan, "below": math.nan, "steps": 0}
    v, l, h = values[ok], lo[ok], hi[ok]
    return {"inside": float(np.mean((v >= l) & (v <= h))), "above": float(np.mean(v > h)),
            "below": float(np.mean(v < l)), "steps": int(ok.sum())}


def variant_statistics(runs: Sequence[Mapping[str, np.ndarray]],
                       probability: float = 0.95) -> dict[str, Any]:
    """Per-step statistics across the runs of one variant (in run order).

    Args:
        runs: per-run arrays (:data:`RUN_ARRAYS`), each with ``K_i + 1`` steps.
        probability: probability of the two-sided chi-square bounds.

    Returns:
        ``steps`` (K+1,) and, per quantity ``robot`` (3 dof), ``position`` (2 dof) and
        ``landmark`` (2 dof): ``anees_<q>``, ``count_<q>`` (runs with a finite value),
        ``lo_<q>`` / ``hi_<q>`` (bounds for that count); ``anis`` (per step, the sum of NIS
        over runs divided by the sum of their dof: 1 for a consistent filter) with
        ``count_nis_dof``, ``lo_nis`` / ``hi_nis`` (bounds of chi2(D) / D);
        ``rms_position`` (m), ``rms_heading`` (rad) across runs and the filter's
        ``sigma2_position`` = 2 sqrt(mean trace P_xy), ``sigma2_heading`` = 2 sqrt(mean
        P_theta); and ``summary`` (shares of steps inside / above / below the bounds, mean
        ANEES, the mean over runs of each run's time-averaged NEES ``<q>_run_mean`` with
        its standard error ``<q>_run_mean_se`` (:func:`_run_means`), association totals,
        step time and memory figures, run count).
    """
    if not runs:
        raise CmlError("no finished runs to summarize")
    width = max(np.asarray(r["robot_nees"]).shape[0] for r in runs)
    out: dict[str, Any] = {"steps": np.arange(width)}
    summary: dict[str, Any] = {"runs": len(runs), "probability": probability}
    for q, key, dof in (("robot", "robot_nees", 3), ("position", "position_nees", 2),
                        ("landmark", "landmark_nees", 2)):
        if key not in runs[0]:
            continue
        N = _stack(runs, key, width)
        count = np.sum(np.isfinite(N), axis=0)
        a = _nanmean0(N)
        lo, hi = anees_bounds_for_counts(count, dof, probability)
        out[f"anees_{q}"], out[f"count_{q}"], out[f"lo_{q}"], out[f"hi_{q}"] = a, count, lo, hi
        share = _share(a, lo, hi)
        summary[f"{q}_inside"] = share["inside"]
        summary[f"{q}_above"] = share["above"]
        summary[f"{q}_below"] = share["below"]
        summary[f"{q}_steps"] = share["steps"]
        summary[f"{q}_anees_mean"] = float(np.nanmean(a)) if np.isfinite(a).any() else math.nan
        summary[f"{q}_dof"] = dof
        summary[f"{q}_bounds"] = list(anees_bounds(len(runs), dof, probability))
        run_mean, run_se = _run_means(N)
        summary[f"{q}_run_mean"], summary[f"{q}_run_mean_se"] = run_mean, run_se
    # NIS of every update: per step, sum(NIS) ~ chi2(sum dof) over the runs that updated
    nis_sum = np.zeros(width)
    dof_sum = np.zeros(width)
    all_nis = []
    for r in runs:
        u = np.asarray(r.get("nis", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
        u = u[np.isfinite(u[:, 1]) & (u[:, 2] > 0) & (u[:, 0] < width)]
        np.add.at(nis_sum, u[:, 0].astype(int), u[:, 1])
        np.add.at(dof_sum, u[:, 0].astype(int), u[:, 2])
        all_nis.append(u)
    with np.errstate(invalid="ignore", divide="ignore"):
        anis = np.where(dof_sum > 0, nis_sum / np.maximum(dof_sum, 1), np.nan)
    lo_n, hi_n = mean_chi2_bounds(dof_sum, dof_sum, probability)
    out.update(anis=anis, count_nis_dof=dof_sum, lo_nis=lo_n, hi_nis=hi_n)
    share = _share(anis, lo_n, hi_n)
    U = np.concatenate(all_nis) if all_nis else np.zeros((0, 3))
    summary.update(nis_inside=share["inside"], nis_above=share["above"],
                   nis_below=share["below"], nis_updates=int(U.shape[0]),
                   nis_per_dof=float(U[:, 1].sum() / U[:, 2].sum()) if U.size else math.nan,
                   nis_single_inside=float(np.mean(U[:, 1] <= chi2_bound(U[:, 2], probability)))
                   if U.size else math.nan)
    # RMS errors across runs and the filter's own mean 2-sigma
    if "error" in runs[0] and "cov_diag" in runs[0]:
        E = _stack(runs, "error", width)
        C = _stack(runs, "cov_diag", width)
        out["rms_position"] = np.sqrt(_nanmean0(E[:, :, 0] ** 2 + E[:, :, 1] ** 2))
        out["rms_heading"] = np.sqrt(_nanmean0(E[:, :, 2] ** 2))
        out["sigma2_position"] = 2 * np.sqrt(_nanmean0(C[:, :, 0] + C[:, :, 1]))
        out["sigma2_heading"] = 2 * np.sqrt(_nanmean0(C[:, :, 2]))
        summary["rms_position_final_m"] = float(out["rms_position"][-1])
        summary["rms_heading_final_rad"] = float(out["rms_heading"][-1])
    # association outcomes
    if "association" in runs[0]:
        names = [str(n) for n in np.asarray(runs[0]["association_names"]).tolist()]
        tot = np.sum([np.asarray(r["association"], dtype=float) for r in runs], axis=0)
        summary["association"] = {n: int(v) for n, v in zip(names, tot, strict=True)}
    for key, agg in (("ate_rmse_m", "ate_rmse_m_mean"),):
        if key in runs[0]:
            summary[agg] = float(np.mean([float(r[key]) for r in runs]))
    if "step_ms" in runs[0]:
        ms = np.concatenate([np.asarray(r["step_ms"], dtype=float).ravel() for r in runs])
        summary["step_ms_median"] = float(np.median(ms)) if ms.size else math.nan
        summary["step_ms_p95"] = float(np.percentile(ms, 95)) if ms.size else math.nan
    if "peak_rss_mb" in runs[0]:
        summary["peak_rss_mb_max"] = float(max(float(r["peak_rss_mb"]) for r in runs))
    out["summary"] = summary
    return out


def sweep_statistics(result: SweepResult, probability: float = 0.95) -> dict[str, Any]:
    """:func:`variant_statistics` of every variant of a sweep, with its failed runs
    (``summary.failed``, and ``failures``: index, seed and error of each)."""
    stats: dict[str, Any] = {}
    for v in result.variants():
        ok = result.successes(v)
        failed = result.failures(v)
        if ok:
            s = variant_statistics([o.values for o in ok if o.values is not None], probability)
        else:
            s = {"summary": {"runs": 0}}
        s["summary"]["failed"] = len(failed)
        s["failures"] = [{"index": o.task.index, "seed": o.task.seed, "error": o.error}
                         for o in failed]
        stats[v] = s
    return stats


__all__ = [
    "RUN_ARRAYS",
    "ResultStore",
    "RunOutcome",
    "SweepConfig",
    "SweepInterrupted",
    "SweepResult",
    "Task",
    "anees_bounds_for_counts",
    "derive_seeds",
    "execute_task",
    "make_tasks",
    "run_sweep",
    "sweep_statistics",
    "variant_statistics",
]
