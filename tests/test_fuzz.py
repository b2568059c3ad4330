"""Bounded fuzzing of the input boundary (a few seconds per target; the deep profile is
``benchmarks/bench_fuzz.py``): the scenario loader, every log reader, the SCIP decoder and
the run-record loader give a result of finite numbers or the project's own one-line error
naming the place, never another exception or a hang (see :mod:`tests.fuzz_targets`)."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests import fuzz_targets as ft

BOUNDED = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                   suppress_health_check=list(HealthCheck))
PER_INPUT_S = 20.0


@pytest.fixture(scope="module")
def work():
    w = ft.Workdir()
    yield w
    w.close()


def test_scenario_loader(work):
    outcomes = []

    @BOUNDED
    @given(ft.scenario_texts())
    def one(text):
        with ft.deadline(PER_INPUT_S):
            outcomes.append(ft.scenario_target(work, text))

    one()
    assert "refused" in outcomes  # the mutations reach the validation


@pytest.mark.parametrize("reader", sorted(ft.LOG_SEEDS))
def test_log_readers(work, reader):
    outcomes = []

    @settings(BOUNDED, max_examples=40)
    @given(ft.log_inputs(reader), st.booleans())
    def one(data_gz, skip):
        data, _ = data_gz
        with ft.deadline(PER_INPUT_S):
            outcomes.append(ft.log_target(work, reader, data, skip))

    one()
    assert set(outcomes) <= {"ok", "refused"}


def test_scip_decoder():
    outcomes = []

    @settings(BOUNDED, max_examples=200)
    @given(ft.scip_replies())
    def one(lines):
        with ft.deadline(PER_INPUT_S):
            outcomes.append(ft.scip_target(lines))

    one()
    assert {"ok", "refused"} <= set(outcomes)


def test_record_loader(work, tmp_path_factory):
    seed = ft.make_record(tmp_path_factory.mktemp("record"))
    outcomes = []

    @BOUNDED
    @given(ft.record_inputs(seed))
    def one(data):
        with ft.deadline(PER_INPUT_S):
            outcomes.append(ft.record_target(work, data))

    one()
    assert "refused" in outcomes


@pytest.mark.parametrize("line", [
    b'{"step": 1, "time": NaN, "delta": [0, 0, 0], "delta_cov": [[1,0,0],[0,1,0],[0,0,1]]}',
    b'{"step": 1, "time": 0.1, "delta": [Infinity, 0, 0], '
    b'"delta_cov": [[1,0,0],[0,1,0],[0,0,1]]}',
    b'{"step": 1, "time": 0.1, "delta": [0, 0], "delta_cov": [[1,0],[0,1]]}',
    b'[1, 2, 3]',
    b'\xff\xfe{"step": 1}',
])
def test_record_loader_refuses_bad_steps(work, tmp_path_factory, line):
    seed = ft.make_record(tmp_path_factory.mktemp("record"))
    head = seed.split(b"\n")[0]
    path = work.path / "bad.jsonl"
    path.write_bytes(head + b"\n" + line + b"\n")
    from cmlkernel.errors import DataFormatError
    from cmlkernel.record import RunRecord

    with pytest.raises(DataFormatError, match=rf"{path}:2: bad step record"):
        RunRecord.load(path)


@pytest.mark.parametrize("patch", [
    {"sensors": [{"type": {}}]}, {"sensors": [{"type": [1]}]}, {"seed": {}},
    {"world": {"changes": [{"step": {}, "action": "move", "id": "box", "by": [1, 0]}]}},
    {"world": {"polygons": [{"id": [], "points": [[0, 0], [1, 0], [1, 1]]}]}},
    {"filter": {"association": {}}}, {"filter": {"linearization": []}},
])
def test_scenario_loader_found_cases(work, patch):
    """Inputs the deep profile found or that sit next to them: unhashable values where a
    name is expected."""
    import yaml

    data = {**ft.SMALL_SCENARIO, **patch}
    assert ft.scenario_target(work, yaml.safe_dump(data).encode()) == "refused"


@pytest.mark.parametrize("value", ["inf", "nan", "-inf", "1e999"])
def test_carmen_param_must_be_finite(work, value):
    """A laser offset of ``inf`` in a PARAM line made scans with a non-finite sensor pose
    (found by the deep profile): now a bad line."""
    text = ft._seed(ft.LOG_SEEDS["carmen"]).replace(
        b"robot_frontlaser_offset 0.1", b"robot_frontlaser_offset " + value.encode())
    assert ft.log_target(work, "carmen", text, False) == "refused"
    assert ft.log_target(work, "carmen", text, True) == "ok"


def test_urg_ticks_too_far_apart_are_a_bad_line(work):
    """Encoder ticks whose difference overflows the increment gave an odometry error that
    named no file (found by the deep profile): now a bad line."""
    lines = ft._seed(ft.LOG_SEEDS["urg"]).split(b"\n")
    tok = lines[1].split(b" ")
    tok[2] = tok[3] = b"1" + b"0" * 300
    lines[1] = b" ".join(tok)
    text = b"\n".join(lines)
    assert ft.log_target(work, "urg", text, False) == "refused"
    assert ft.log_target(work, "urg", text, True) == "ok"


@pytest.mark.parametrize("reader,line,value", [
    ("utias", 2, b"1e308"), ("utias", 2, b"-1e200"), ("utias_measurements", 2, b"1e308"),
])
def test_utias_values_out_of_range_are_bad_lines(work, reader, line, value):
    """A speed or range of 1e308 overflowed the noise model (an infinite covariance; an
    OverflowError) (found by the deep profile): now a bad line naming file and line."""
    lines = ft._seed(ft.LOG_SEEDS[reader]).split(b"\n")
    k = next(i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith(b"#"))
    tok = lines[k].split()
    tok[line] = value
    lines[k] = b" ".join(tok)
    text = b"\n".join(lines)
    assert ft.log_target(work, reader, text, False) == "refused"
    assert ft.log_target(work, reader, text, True) == "ok"


@pytest.mark.parametrize("text", [
    b"     1.000      2.000     0.0000\n     1.000      2.000     0.0000\n",
    b"     1.000   1e308     0.0000\n     1.025      2.000     0.0000\n     1.050  2.0  0.1\n",
])
def test_victoria_park_inputs_found_cases(work, text):
    """Two inputs at one time stamp (an IndexError of an empty block) and a speed that
    overflows the increments (found by the deep profile)."""
    assert ft.log_target(work, "victoria_park", text, False) in ("ok", "refused")
    assert ft.log_target(work, "victoria_park", text, True) == "ok"


def test_record_with_infinite_ids_is_refused(work, tmp_path_factory):
    """``feature_id: Infinity`` raised an OverflowError (found by the deep profile)."""
    seed = ft.make_record(tmp_path_factory.mktemp("record"))
    text = seed.replace(b'"feature_id": 1', b'"feature_id": Infinity', 1)
    assert text != seed
    assert ft.record_target(work, text) == "refused"
