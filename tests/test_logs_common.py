"""Shared reader machinery: line sources, error reporting, statistics, merging, cutting."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from cmlkernel.errors import CovarianceError, DataFormatError
from cmlkernel.types import Odometry
from sensors.logs.common import (
    BadLine,
    Clock,
    DataNotFoundError,
    IncrementNoise,
    LineSource,
    PositionFix,
    ReaderStats,
    Reason,
    check_covariances,
    floats,
    merge_by_time,
    pose_increments,
    prevalidated,
    resolve_data_dir,
    split_at,
)


def _write(tmp_path: Path, name: str, text: str, compress: bool = False) -> Path:
    p = tmp_path / name
    if compress:
        with gzip.open(p, "wt") as fh:
            fh.write(text)
    else:
        p.write_text(text)
    return p


@pytest.mark.parametrize("compress", [False, True])
def test_line_source_skips_comments_and_blank_lines(tmp_path, compress):
    p = _write(tmp_path, "a.log", "# header\n\n1 2\n  # indented comment\n3 4\n", compress)
    src = LineSource(p, ReaderStats())
    assert list(src.lines()) == [(3, ["1", "2"]), (5, ["3", "4"])]


def test_bad_line_names_file_and_line(tmp_path):
    p = _write(tmp_path, "b.dat", "1 2\n3 x\n5 6\n")
    src = LineSource(p, ReaderStats())
    with pytest.raises(DataFormatError) as ei:
        list(src.records(lambda tk: floats(tk, 0, 2, "a b")))
    assert ei.value.line == 2 and ei.value.path == str(p)
    assert f"{p}:2" in str(ei.value) and "'x'" in str(ei.value)


def test_skip_mode_counts_bad_lines_and_keeps_examples(tmp_path):
    p = _write(tmp_path, "c.dat", "1 2\n3 x\n5\nnan 1\n7 8\n")
    stats = ReaderStats(max_examples=2)
    src = LineSource(p, stats, skip_bad_lines=True)
    out = [v.tolist() for _, v in src.records(lambda tk: floats(tk, 0, 2, "a b"))]
    assert out == [[1.0, 2.0], [7.0, 8.0]]
    assert stats[Reason.BAD_LINE] == 3
    assert len(stats.examples) == 2 and ":2:" in stats.examples[0] and ":3:" in stats.examples[1]
    assert stats.as_dict()["counts"] == {"bad_line": 3}
    assert "bad_line: 3" in stats.report()


def test_floats_rejects_non_finite_and_short_lines():
    with pytest.raises(BadLine, match="non-finite"):
        floats(["1", "inf"], 0, 2, "v")
    with pytest.raises(BadLine, match="non-finite"):
        floats([str(i) for i in range(20)] + ["nan"], 0, 21, "v")
    with pytest.raises(BadLine, match="expected 3"):
        floats(["1", "2"], 0, 3, "v")


def test_missing_file_is_a_data_format_error(tmp_path):
    with pytest.raises(DataFormatError, match="cannot open"):
        list(LineSource(tmp_path / "none.dat", ReaderStats()).lines())


def test_clock_raises_or_clamps(tmp_path):
    src = LineSource(tmp_path / "x", ReaderStats())
    c = Clock(src)
    assert c.check(1.0, 1) == 1.0
    with pytest.raises(DataFormatError, match="before the previous"):
        c.check(0.5, 2)
    stats = ReaderStats()
    c = Clock(LineSource(tmp_path / "x", stats), clamp=True)
    c.check(2.0, 1)
    assert c.check(1.0, 2) == 2.0 and stats[Reason.TIME_BACKWARDS] == 1


def test_merge_by_time_is_lazy_and_stable():
    a = (PositionFix(time=t, xy=np.zeros(2)) for t in (0.0, 1.0, 2.0))
    b = iter([PositionFix(time=1.0, xy=np.ones(2)), PositionFix(time=1.5, xy=np.ones(2))])
    out = [(e.time, float(e.xy[0])) for e in merge_by_time(a, b)]
    assert out == [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (1.5, 1.0), (2.0, 0.0)]


def test_split_at_cuts_intervals_and_preserves_total_length():
    starts = np.array([0.0, 1.0, 2.0])
    ends = np.array([1.0, 2.0, 3.0])
    cuts = iter([-1.0, 0.25, 1.0, 1.5, 1.7, 5.0])
    pending: list[float] = []
    out = list(split_at(starts, ends, cuts, pending))
    assert out == [
        (0, 0.0, 0.25),
        (0, 0.25, 1.0),
        (1, 1.0, 1.5),
        (1, 1.5, 1.7),
        (1, 1.7, 2.0),
        (2, 2.0, 3.0),
    ]
    # the look-ahead survives across calls
    assert pending == [5.0]
    out2 = list(split_at(np.array([4.0]), np.array([6.0]), cuts, pending))
    assert out2 == [(0, 4.0, 5.0), (0, 5.0, 6.0)]


def test_increment_noise_is_sampling_invariant():
    noise = IncrementNoise(
        trans_per_m=0.1, rot_per_m=0.05, rot_per_rad=0.1, trans_floor=0.0, rot_floor=0.0
    )
    whole = noise.covariance(np.array([1.0, 0.0, 0.4]))
    parts = noise.covariance(np.tile([0.1, 0.0, 0.04], (10, 1))).sum(0)
    np.testing.assert_allclose(parts, whole)
    assert whole[0, 0] == pytest.approx(0.01)
    assert whole[2, 2] == pytest.approx(0.05**2 + 0.1**2 * 0.4)


def test_pose_increments_compose_back_to_the_poses():
    from cmlkernel import geometry as geo

    rng = np.random.default_rng(3)
    poses = np.cumsum(rng.normal(size=(6, 3)) * [0.3, 0.3, 0.2], axis=0)
    poses[:, 2] = geo.wrap_angle(poses[:, 2])
    incs = list(pose_increments(((float(i), p) for i, p in enumerate(poses)), IncrementNoise()))
    assert len(incs) == 5 and incs[-1].time == 5.0
    p = poses[0]
    for inc in incs:
        p = geo.compose(p, inc.delta)
    np.testing.assert_allclose(geo.pose_difference(p, poses[-1]), 0, atol=1e-12)


def test_check_covariances_and_prevalidated():
    good = np.stack([np.eye(3), 2 * np.eye(3)])
    check_covariances(good, "x")
    bad = good.copy()
    bad[1, 0, 1] = 1.0
    with pytest.raises(CovarianceError, match="symmetric"):
        check_covariances(bad, "x")
    neg = good.copy()
    neg[0, 2, 2] = -1.0
    with pytest.raises(CovarianceError, match="positive"):
        check_covariances(neg, "x")
    o = prevalidated(Odometry, delta=np.array([1.0, 0, 0]), cov=np.eye(3))
    assert o.time == 0.0 and not o.delta.flags.writeable
    # same fields as a validated construction
    ref = Odometry(delta=[1.0, 0, 0], cov=np.eye(3))
    assert {k: repr(v) for k, v in vars(o).items()} == {k: repr(v) for k, v in vars(ref).items()}


def test_resolve_data_dir(tmp_path, monkeypatch):
    assert resolve_data_dir(tmp_path) == tmp_path
    with pytest.raises(DataNotFoundError, match="--data-dir"):
        resolve_data_dir(tmp_path / "missing")
    monkeypatch.setenv("CML_DATA", str(tmp_path))
    assert resolve_data_dir() == tmp_path
    monkeypatch.setenv("CML_DATA", str(tmp_path / "nope"))
    with pytest.raises(DataNotFoundError, match="CML_DATA"):
        resolve_data_dir()
