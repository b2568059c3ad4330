"""Fuzz targets of the input boundary, shared by ``tests/test_fuzz.py`` (bounded, in
``make test``) and ``benchmarks/bench_fuzz.py`` (the deep profile).

Each target takes one hypothesis-generated input, feeds it through a loader and checks the
outcome. Allowed: a result whose numbers are finite (what would reach the filter), or the
project's own error (:class:`~cmlkernel.errors.CmlError`) naming the place (the file, and
the key or line). Anything else, another exception, a non-finite number or an error that
names no place, fails the target. Hangs are caught by the callers' deadlines.

Inputs are mutations of valid inputs (the test fixtures and a small scenario): bytes
flipped, inserted, deleted or replaced by random bytes, lines of random bytes, tokens
replaced by extreme numbers (``nan``, ``inf``, ``1e308``, ``-0``), files cut short, gzip
streams cut short.
"""

from __future__ import annotations

import contextlib
import copy
import gzip
import itertools
import math
import shutil
import signal
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from hypothesis import strategies as st

import features  # noqa: F401  - registers the built-in feature types
from cmlkernel.errors import CmlError

FIXTURES = Path(__file__).parent / "fixtures" / "logs"

#: events read from one fuzzed log at most (the fixtures are short; a mutation that
#: makes a reader loop forever shows up as a hang of the caller's deadline, not here)
MAX_EVENTS = 5_000

EXTREME = ["nan", "NaN", "inf", "-inf", "1e308", "-1e308", "1e-320", "-0", "0", "",
           "9" * 40, "0x10", "1_000", "\u00e9", "\x00", "1e9999", "-1", "1.5.2", "+"]


class FuzzFailure(AssertionError):
    """An outcome the input boundary does not allow."""


class Hang(FuzzFailure):
    """One input took longer than its deadline."""


@contextlib.contextmanager
def deadline(seconds: float) -> Iterator[None]:
    """Fail with :class:`Hang` when the block runs longer than ``seconds`` (SIGALRM; the
    main thread only)."""
    def alarm(signum: int, frame: Any) -> None:
        raise Hang(f"no outcome after {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ----------------------------------------------------------------------------- mutation


@st.composite
def mutated_bytes(draw: st.DrawFn, seed: bytes) -> bytes:
    """``seed`` after one to four random edits (flips, inserts, deletes, extreme tokens,
    random lines, truncation)."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "token", "line", "cut",
                                   "dup"]))
        n = len(data)
        pos = draw(st.integers(0, max(n - 1, 0)))
        if op == "flip" and n:
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete" and n:
            del data[pos: pos + draw(st.integers(1, 32))]
        elif op == "token":
            lines = bytes(data).split(b"\n")
            k = draw(st.integers(0, len(lines) - 1))
            tok = lines[k].split()
            if tok:
                j = draw(st.integers(0, len(tok) - 1))
                tok[j] = draw(st.sampled_from(EXTREME)).encode()
                lines[k] = b" ".join(tok)
            data = bytearray(b"\n".join(lines))
        elif op == "line":
            lines = bytes(data).split(b"\n")
            k = draw(st.integers(0, len(lines)))
            lines.insert(k, draw(st.binary(min_size=1, max_size=60)).replace(b"\n", b" "))
            data = bytearray(b"\n".join(lines))
        elif op == "cut":
            data = data[:pos]
        elif op == "dup":
            lines = bytes(data).split(b"\n")
            k = draw(st.integers(0, len(lines) - 1))
            lines.insert(k, lines[k])
            data = bytearray(b"\n".join(lines))
    return bytes(data)


def maybe_gzip(draw: st.DrawFn, data: bytes) -> tuple[bytes, bool]:
    """``data`` plain, or gzip-compressed and possibly cut short."""
    if not draw(st.booleans()):
        return data, False
    z = gzip.compress(data)
    if draw(st.booleans()):
        z = z[: draw(st.integers(0, len(z)))]
    return z, True


# ----------------------------------------------------------------------------- outcomes


def finite_event(ev: Any) -> None:
    """Every number of a reader's event that reaches the filter is finite."""
    for name in ("delta", "cov", "pose", "xy", "angles", "sensor"):
        v = getattr(ev, name, None)
        if v is not None and not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise FuzzFailure(f"non-finite {type(ev).__name__}.{name}: {v}")
    if hasattr(ev, "ranges") and hasattr(ev, "valid"):
        r = np.asarray(ev.ranges, dtype=float)[np.asarray(ev.valid, dtype=bool)]
        if not np.all(np.isfinite(r)):
            raise FuzzFailure(f"non-finite valid range in {type(ev).__name__}")
    ms = getattr(ev, "measurements", None)
    for m in ms if isinstance(ms, (list, tuple)) else ():
        if not (np.all(np.isfinite(m.z)) and np.all(np.isfinite(m.R))):
            raise FuzzFailure("non-finite measurement")
    t = getattr(ev, "time", 0.0)
    if not math.isfinite(float(t)):
        raise FuzzFailure(f"non-finite time {t}")


def expect(run: Callable[[], Any], places: list[str]) -> str:
    """Run ``run``; a :class:`CmlError` must name one of ``places``. Returns ``"ok"`` or
    ``"refused"``; raises :class:`FuzzFailure` (or lets the foreign exception through)
    otherwise."""
    try:
        run()
    except CmlError as e:
        text = str(e)
        if "\n" in text.strip():
            raise FuzzFailure(f"message of more than one line: {text!r}") from e
        if places and not any(p in text for p in places):
            raise FuzzFailure(f"error names no place ({places}): {text}") from e
        return "refused"
    return "ok"


def drain(events: Iterator[Any]) -> int:
    n = 0
    for ev in itertools.islice(events, MAX_EVENTS):
        finite_event(ev)
        n += 1
    return n


# ----------------------------------------------------------------------------- targets


class Workdir:
    """A scratch folder per target (inputs are written to files: the readers take paths)."""

    def __init__(self) -> None:
        self.path = Path(tempfile.mkdtemp(prefix="cml-fuzz-"))

    def close(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


SMALL_SCENARIO: dict[str, Any] = {
    "name": "fuzz", "seed": 3,
    "world": {"landmarks": [[5, 3], [10, -3], [15, 4]],
              "polygons": [{"id": "box", "points": [[1, 1], [2, 1], [2, 2]]}],
              "changes": [{"step": 5, "action": "move", "id": "box", "by": [0.5, 0]}]},
    "trajectory": {"waypoints": [[0, 0], [20, 0], [20, 6], [0, 6]], "speed": 2.0,
                   "loops": 1, "dt": 0.1, "switch_distance": 1.5},
    "robot": {"sigma_v": 0.05, "sigma_omega_deg": 1.0},
    "sensors": [{"type": "range_bearing", "max_range": 12.0, "fov_deg": 180, "rate_hz": 5,
                 "sigma_range": 0.1, "sigma_bearing_deg": 1.0, "clutter": 0.5}],
    "filter": {"linearization": "standard", "association": "known"},
}

SCALARS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**20, 10**20),
    st.sampled_from([0, -1, 1e9, 1e-9, 1e308, "1.0e9", "abc", "", None, True, [], {}]),
    st.text(max_size=12))


@st.composite
def scenario_texts(draw: st.DrawFn) -> bytes:
    """A small scenario with a few values replaced (numbers, strings, lists, mappings),
    keys dropped or duplicated, written as YAML; or its YAML text mutated as bytes."""
    data = copy.deepcopy(SMALL_SCENARIO)
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_leaf_paths(data))  # again: an edit may replace a whole subtree
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = data
        for k in path[:-1]:
            parent = parent[k]
        if draw(st.integers(0, 9)) == 0 and isinstance(parent, dict):
            parent.pop(path[-1], None)
        else:
            try:
                parent[path[-1]] = draw(SCALARS)
            except (IndexError, KeyError, TypeError):
                pass
    text = yaml.safe_dump(data, sort_keys=False).encode()
    if draw(st.integers(0, 3)) == 0:
        text = draw(mutated_bytes(text))
    return text


def _leaf_paths(d: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    items = d.items() if isinstance(d, dict) else enumerate(d) if isinstance(d, list) else ()
    for k, v in items:
        yield prefix + (k,)
        if isinstance(v, (dict, list)):
            yield from _leaf_paths(v, prefix + (k,))


def scenario_target(work: Workdir, text: bytes) -> str:
    """Load a scenario file and check its resources; a valid one is generated (world and
    trajectory, capped) and every number the filter would see is finite."""
    from cmlkernel.config import to_mapping
    from sensors.sim.limits import check_resources
    from sensors.sim.scenario import load_scenario
    from sensors.sim.trajectory import generate
    from sensors.sim.world import World

    path = work.path / "scenario.yaml"
    path.write_bytes(text)

    def run() -> None:
        sc = load_scenario(path)
        est = check_resources(sc, source=str(path))
        for v in _floats(to_mapping(sc)):
            if math.isnan(v):
                raise FuzzFailure("NaN accepted in a scenario")
        if est.steps <= 5_000 and est.landmarks <= 1_000:
            world = World.build(sc.world, np.random.default_rng(0))
            traj = generate(sc.trajectory)
            if not (np.all(np.isfinite(world.landmarks)) and np.all(np.isfinite(traj.poses))):
                raise FuzzFailure("non-finite world or trajectory")

    return expect(run, [str(path)])


def _floats(d: Any) -> Iterator[float]:
    if isinstance(d, dict):
        for v in d.values():
            yield from _floats(v)
    elif isinstance(d, (list, tuple)):
        for v in d:
            yield from _floats(v)
    elif isinstance(d, float):
        yield d


def _seed(name: str) -> bytes:
    return (FIXTURES / name).read_bytes()


LOG_SEEDS = {
    "carmen": "carmen/small.log",
    "urg": "urg/small.dat",
    "sonar_uci": "sonar/ring4.csv",
    "utias": "utias/Robot1_Odometry.dat",
    "utias_measurements": "utias/Robot1_Measurement.dat",
    "victoria_park": "victoria_park/inputs.dat",
    "victoria_park_measurements": "victoria_park/measurements.dat",
    "victoria_park_gps": "victoria_park/gps.dat",
}


@st.composite
def log_inputs(draw: st.DrawFn, reader: str) -> tuple[bytes, bool]:
    data = draw(mutated_bytes(_seed(LOG_SEEDS[reader])))
    return maybe_gzip(draw, data)


def log_target(work: Workdir, reader: str, data: bytes, skip_bad_lines: bool) -> str:
    """Read a mutated log to the end (at most :data:`MAX_EVENTS` events)."""
    from sensors.logs.carmen import CarmenReader
    from sensors.logs.sonar_uci import UciSonarConfig, UciSonarReader
    from sensors.logs.urg import UrgReader
    from sensors.logs.utias import UtiasReader
    from sensors.logs.victoria_park import VictoriaParkReader

    seed = FIXTURES / LOG_SEEDS[reader]
    if reader.startswith(("utias", "victoria_park")):
        folder = work.path / reader
        shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(seed.parent, folder)
        path = folder / seed.name
        path.write_bytes(data)
        if reader.startswith("utias"):
            def make() -> Any:
                return UtiasReader(1, folder, skip_bad_lines=skip_bad_lines)
        else:
            def make() -> Any:
                return VictoriaParkReader(folder, skip_bad_lines=skip_bad_lines)
    else:
        path = work.path / seed.name
        path.write_bytes(data)
        if reader == "carmen":
            def make() -> Any:
                return CarmenReader(path, skip_bad_lines=skip_bad_lines)
        elif reader == "urg":
            def make() -> Any:
                return UrgReader(path, skip_bad_lines=skip_bad_lines)
        else:
            def make() -> Any:
                return UciSonarReader(path, config=UciSonarConfig(n_sensors=4),
                                      skip_bad_lines=skip_bad_lines)

    def run() -> None:
        r = make()
        drain(r.events())
        for k in r.stats.counts:
            if not (k.isascii() and k.isprintable()):
                raise FuzzFailure(f"reader statistics key {k!r}")

    return expect(run, [path.name, str(path.parent)])


@st.composite
def scip_replies(draw: st.DrawFn) -> list[bytes]:
    """A valid MD reply (echo, status, data lines with checksums), mutated."""
    from sensors import urg

    n = draw(st.integers(0, 40))
    values = draw(st.lists(st.integers(0, 2**18 - 1), min_size=n, max_size=n))
    data = "".join(urg.encode(v, 3) for v in values)
    stamp = urg.encode(draw(st.integers(0, 2**24 - 1)), 4)
    payload = stamp + data
    lines = [b"MD0044072501001", urg.encode_line("99").encode()]
    lines += [urg.encode_line(payload[i:i + 64]).encode() for i in range(0, len(payload), 64)]
    blob = b"\n".join(lines)
    if draw(st.booleans()):
        blob = draw(mutated_bytes(blob))
    return blob.split(b"\n")


def scip_target(lines: list[bytes]) -> str:
    """Check a reply and decode its scan data: a result or a :class:`ScipError`."""
    from sensors import urg

    def run() -> None:
        reply = urg.parse_reply(lines, urg.ReplyKind.DATA)
        data = reply.data
        if len(data) >= 4:
            urg.decode(data[:4])
            body = data[4:]
            vals = urg.decode_array(body[: len(body) - len(body) % 3], 3)
            if vals.size and (vals.min() < 0 or vals.max() >= 2**18):
                raise FuzzFailure(f"decoded value out of range: {vals.min()}..{vals.max()}")

    return expect(run, [])


@st.composite
def record_inputs(draw: st.DrawFn, seed: bytes) -> bytes:
    """A run record with a few numbers replaced by extremes, or its bytes mutated."""
    import json

    lines = seed.split(b"\n")
    if draw(st.booleans()):
        k = draw(st.integers(0, len(lines) - 1))
        if lines[k].strip():
            d = json.loads(lines[k])
            _replace_number(d, draw)
            lines[k] = json.dumps(d).encode()
        return b"\n".join(lines)
    return draw(mutated_bytes(seed))


def _replace_number(d: Any, draw: st.DrawFn) -> None:
    slots: list[tuple[Any, Any]] = []

    def walk(x: Any) -> None:
        items = x.items() if isinstance(x, dict) else enumerate(x) if isinstance(x, list) else ()
        for k, v in items:
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                slots.append((x, k))
            elif isinstance(v, (dict, list)):
                walk(v)

    walk(d)
    if slots:
        x, k = draw(st.sampled_from(slots))
        x[k] = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e308, "1", None, [1, 2]]))


def record_target(work: Workdir, data: bytes) -> str:
    """Load a mutated run record: a record of finite numbers or an error naming the file
    and line."""
    from cmlkernel.record import RunRecord

    path = work.path / "record.jsonl"
    path.write_bytes(data)

    def run() -> None:
        rec = RunRecord.load(path)
        for s in rec.steps:
            if s.delta is not None and not np.all(np.isfinite(s.delta)):
                raise FuzzFailure("non-finite increment loaded")
            for p in s.pairings:
                if not np.all(np.isfinite(p.measurement.z)):
                    raise FuzzFailure("non-finite measurement loaded")

    return expect(run, [str(path)])


def make_record(folder: Path) -> bytes:
    """The run record of a short simulation (the seed of the record target)."""
    from sensors.sim.run import simulate
    from sensors.sim.scenario import scenario_from_mapping

    sc = scenario_from_mapping({**SMALL_SCENARIO, "world": {
        "landmarks": SMALL_SCENARIO["world"]["landmarks"]},
        "trajectory": {**SMALL_SCENARIO["trajectory"], "max_steps": 40}})
    res = simulate(sc)
    assert res.cml is not None and res.cml.record is not None
    path = folder / "seed_record.jsonl"
    res.cml.record.save(path)
    return path.read_bytes()
