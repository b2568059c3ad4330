"""Run outputs: ``summary.json``, TUM trajectories, the resolved configuration, map plots.

Files are written to a temporary name and renamed into place, so an interrupted or failed
run never leaves a file that looks complete. A whole run writes into a staging folder
beside its output folder (:func:`staged_outputs`) and its files replace the previous run's
only when it completes: the folder holds one complete run or the previous one. Names that
come from input (a scenario's ``name``) become file names through :func:`safe_name`.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import unicodedata
import uuid
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel.geometry import wrap_angle
from cmlkernel.linalg import symmetrized

Array = NDArray[np.float64]


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.part")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
    os.replace(tmp, path)
    return path


#: longest file name :func:`safe_name` returns (characters)
SAFE_NAME_MAX = 80

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(text: str, fallback: str = "run") -> str:
    """``text`` as one safe file name: letters, digits, ``.``, ``_`` and ``-`` only (other
    runs of characters, path separators included, become ``_``; accents are dropped), no
    runs of dots and no leading or trailing dots or separators (so never ``..``), at most
    :data:`SAFE_NAME_MAX` characters; ``fallback`` when nothing is left."""
    ascii_text = unicodedata.normalize("NFKD", str(text)).encode("ascii", "ignore").decode()
    name = re.sub(r"\.{2,}", ".", _UNSAFE.sub("_", ascii_text)).strip("._-")
    name = name[:SAFE_NAME_MAX].strip("._-")
    return name or fallback


#: the file in an output folder listing, per command, the entries its last run wrote
MANIFEST = ".cml-outputs.json"


class OutputFolder:
    """A run's staging folder (``path``, where the run writes) and its destination
    (``final``); made by :func:`staged_outputs`."""

    def __init__(self, final: Path, path: Path, command: str, keep: Sequence[str],
                 markers: Sequence[str]):
        self.final = final
        self.path = path
        self.command = command
        self.keep = tuple(keep)
        self.markers = tuple(markers)

    def persistent(self, name: str) -> Path:
        """``final / name``: an entry written in place, not staged (a resumable store of
        finished runs), created as a folder."""
        p = self.final / name
        p.mkdir(parents=True, exist_ok=True)
        return p

    def commit(self) -> None:
        """Move the staged entries into ``final``, replacing the previous run's.

        The previous run's completion markers (``summary.json``) go first and the new ones
        come last, and the entries the same command wrote last time but not this time are
        removed; files of other commands and the ``keep`` entries are left alone."""
        final = self.final
        final.mkdir(parents=True, exist_ok=True)
        manifest = _read_manifest(final)
        new = sorted(p.name for p in self.path.iterdir())
        for name in self.markers:
            _remove(final / name)
        for name in sorted(set(manifest.get(self.command, [])) - set(new) - set(self.keep)):
            _remove(final / name)
        for name in sorted(new, key=lambda n: n in self.markers):
            target = final / name
            if target.is_dir() and not target.is_symlink():
                _remove(target)
            os.replace(self.path / name, target)
        manifest[self.command] = sorted(set(new) | set(self.keep))
        atomic_write(final / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        shutil.rmtree(self.path, ignore_errors=True)


def _read_manifest(folder: Path) -> dict[str, list[str]]:
    try:
        data = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict):
        return {}
    return {str(k): [str(n) for n in v if _is_plain_name(str(n))]
            for k, v in data.items() if isinstance(v, list)}


def _is_plain_name(name: str) -> bool:
    return bool(name) and name not in (".", "..") and "/" not in name and "\\" not in name


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextlib.contextmanager
def staged_outputs(final: str | Path, command: str, *, keep: Sequence[str] = (),
                   markers: Sequence[str] = ("summary.json",)) -> Iterator[OutputFolder]:
    """Stage a run's outputs in a fresh folder beside ``final`` and move them into
    ``final`` only when the block completes; on an error or interrupt the staging folder
    is removed and ``final`` keeps the previous run.

    The folder is checked (and the staging folder made) on entry, before the run starts:
    ``final`` being a file, lying under a file or in a folder that is not writable raises
    the ``OSError`` naming it. ``keep`` names entries written in place
    (:meth:`OutputFolder.persistent`); ``markers`` the files that say a run is complete,
    moved last. Staging folders left by a killed run are removed by the next run.

    Yields:
        the :class:`OutputFolder`; write into its ``path``.
    """
    final = Path(final)
    for p in (final, *final.parents):
        if p.exists() or p.is_symlink():
            if not p.is_dir():
                raise NotADirectoryError(20, "exists and is not a folder", str(p))
            break
    final.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{final.name or 'out'}.staging-"
    _remove_dead_staging(final.parent, prefix)
    path = final.parent / f"{prefix}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        path.mkdir()
    except OSError as e:  # name the folder the user gave, not the staging name
        raise type(e)(e.errno, e.strerror, str(final.parent)) from None
    folder = OutputFolder(final, path, command, keep, markers)
    try:
        yield folder
        folder.commit()
    finally:
        if path.exists():
            shutil.rmtree(path, ignore_errors=True)


def _remove_dead_staging(parent: Path, prefix: str) -> None:
    """Remove staging folders in ``parent`` whose process no longer runs."""
    with contextlib.suppress(OSError):
        for p in parent.glob(prefix + "*"):
            pid = p.name[len(prefix):].split("-", 1)[0]
            if pid.isdigit() and not _alive(int(pid)):
                shutil.rmtree(p, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def save_figure(fig: Any, path: str | Path, dpi: int = 110,
                bbox_inches: str | None = "tight") -> Path:
    """Save a matplotlib figure to ``path`` through a temporary file and an atomic rename
    (a reader never sees half a PNG), then close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.part{path.suffix}")
    fig.savefig(tmp, dpi=dpi, bbox_inches=bbox_inches)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(path: str | Path, data: Any) -> Path:
    """Write JSON atomically; NaN and infinities become ``null``."""
    return atomic_write(path, json.dumps(_jsonable(data), indent=2) + "\n")


def write_tum(path: str | Path, times: ArrayLike, poses: ArrayLike) -> Path:
    """Write a TUM trajectory: ``t x y z qx qy qz qw`` per line (z = 0, yaw quaternion).

    Time stamps are written at full double precision (the shortest text that reads back
    to the same float, never fewer than six decimals): epoch stamps such as
    ``1248272272.841`` keep their milliseconds, which nine significant digits would round
    to tens of seconds. The pose values keep nine significant digits.
    """
    t = np.asarray(times, dtype=float)
    p = np.asarray(poses, dtype=float)
    half = p[:, 2] / 2
    rows = np.column_stack([t, p[:, 0], p[:, 1], np.zeros_like(t), np.zeros_like(t),
                            np.zeros_like(t), np.sin(half), np.cos(half)])
    lines = "\n".join(
        _tum_time(r[0]) + " " + " ".join(f"{v:.9g}" for v in r[1:]) for r in rows
    )
    return atomic_write(path, lines + "\n")


def _tum_time(t: float) -> str:
    """A time stamp as ``%.6f`` or, when that does not read back exactly, the shortest
    round-trip decimal text (finer than a microsecond)."""
    fixed = f"{t:.6f}"
    return fixed if float(fixed) == t else repr(float(t))


def read_tum(path: str | Path) -> tuple[Array, Array]:
    """Read a TUM trajectory back into times ``(K,)`` and planar poses ``(K, 3)``."""
    data = np.loadtxt(path, ndmin=2)
    yaw = 2 * np.arctan2(data[:, 6], data[:, 7])
    return data[:, 0], np.column_stack([data[:, 1], data[:, 2], wrap_angle(yaw)])


def ellipse_points(mean: ArrayLike, cov: ArrayLike, nsigma: float = 2.0, n: int = 48) -> Array:
    """Points ``(n, 2)`` of the ``nsigma`` ellipse of a 2-D Gaussian."""
    c = np.asarray(cov, dtype=float)[:2, :2]
    w, V = np.linalg.eigh(symmetrized(c))
    w = np.sqrt(np.maximum(w, 0.0)) * nsigma
    a = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)], -1) * w
    return cast(Array, np.asarray(mean, dtype=float)[:2] + circle @ V.T)


def plot_map(
    path: str | Path,
    *,
    est_traj: ArrayLike | None = None,
    true_traj: ArrayLike | None = None,
    features: Sequence[Any] = (),
    true_points: ArrayLike | None = None,
    true_segments: ArrayLike | None = None,
    title: str = "",
    extra_points: Iterable[tuple[ArrayLike, str, str]] = (),
    true_label: str = "true trajectory",
) -> Path:
    """Map plot: true and estimated landmarks (estimates with 2-sigma ellipses), true and
    estimated trajectories, feature geometries (segments, regions) from their types.

    ``features`` are :class:`cmlkernel.pipeline.MappedFeature`-like objects (``ftype``,
    ``x``, ``cov``, ``extent``). ``true_label`` names ``true_traj`` in the legend (a log's
    run passes "reference trajectory": corrected poses or Vicon are a reference, not the
    truth).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    fig, ax = plt.subplots(figsize=(8, 7))
    if true_segments is not None:
        for seg in np.asarray(true_segments, dtype=float).reshape(-1, 2, 2):
            ax.plot(seg[:, 0], seg[:, 1], color="0.6", lw=2, zorder=1)
    if true_points is not None and len(np.asarray(true_points)):
        tp = np.asarray(true_points, dtype=float).reshape(-1, 2)
        ax.scatter(tp[:, 0], tp[:, 1], marker="+", color="k", s=40, label="true landmarks",
                   zorder=2)
    if true_traj is not None:
        tt = np.asarray(true_traj, dtype=float)
        ax.plot(tt[:, 0], tt[:, 1], color="k", lw=1, label=true_label, zorder=2)
    if est_traj is not None:
        et = np.asarray(est_traj, dtype=float)
        ax.plot(et[:, 0], et[:, 1], color="tab:blue", lw=1, label="estimated trajectory",
                zorder=3)
    shown = False
    for f in features:
        ft = f.feature_type()
        geom = ft.geometry(f.x, f.extent)
        if geom.geom_type == "Point":
            e = ellipse_points(f.x[:2], f.cov[:2, :2])
            ax.plot(e[:, 0], e[:, 1], color="tab:red", lw=0.7, zorder=4)
            ax.plot(f.x[0], f.x[1], ".", color="tab:red", ms=3, zorder=4,
                    label=None if shown else "estimated features (2 sigma)")
            shown = True
        else:
            xs, ys = _geom_xy(geom)
            for x, y in zip(xs, ys):
                ax.plot(x, y, color="tab:red", lw=1.5, zorder=4,
                        label=None if shown else "estimated features")
                shown = True
    for pts, style, label in extra_points:
        p = np.asarray(pts, dtype=float).reshape(-1, 2)
        ax.plot(p[:, 0], p[:, 1], style, ms=1, label=label, zorder=1)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3)
    return save_figure(fig, path, dpi=110)


def _geom_xy(geom: Any) -> tuple[list[Any], list[Any]]:
    if hasattr(geom, "geoms"):
        xs, ys = [], []
        for g in geom.geoms:
            a, b = _geom_xy(g)
            xs += a
            ys += b
        return xs, ys
    if geom.geom_type == "Polygon":
        x, y = geom.exterior.xy
    else:
        x, y = geom.xy
    return [list(x)], [list(y)]
