"""The chi-square gate of known association (misread labels as outliers) and the run
loop's handling of known association (no provisional pruning, gate counts in the summary)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

import features  # noqa: F401  (registers the point feature)
from cmlkernel.association import AssociationConfig, KnownAssociation, joint_nis
from cmlkernel.ekf import Ekf
from cmlkernel.errors import ConfigError
from cmlkernel.feature import get_feature_type
from cmlkernel.state import EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Pairing

RB = MeasurementKind.RANGE_BEARING
POINT = get_feature_type("point")


def one_landmark(label: int = 7) -> tuple[State, int]:
    st = State(np.array([0.5, -0.2, 0.3]), np.diag([0.02, 0.02, 0.003]))
    fid = st.add(EntityKind.FEATURE, np.array([4.0, 1.0]), {}, np.diag([0.05, 0.05]),
                 ftype="point", label=label)
    return st, fid


def direct_nis(st: State, fid: int, m: Measurement) -> float:
    """``nu^T S^-1 nu`` with the point's Jacobians and the full joint covariance, by a
    Cholesky solve (independent of the associator's code path)."""
    pred = POINT.predict(st.robot.copy(), st.x(fid).copy(), RB, np.zeros(3))
    nu = POINT.innovation(m.z, pred.z, RB)
    idx = np.r_[0:3, st.entity(fid).slice]
    H = np.hstack([pred.H_pose, pred.H_feature])
    S = H @ st.cov[np.ix_(idx, idx)] @ H.T + m.R
    L = np.linalg.cholesky(S)
    v = np.linalg.solve(L, nu)
    return float(v @ v)


def reading(st: State, fid: int, dr: float, db: float, label: int = 7) -> Measurement:
    pred = POINT.predict(st.robot.copy(), st.x(fid).copy(), RB, np.zeros(3))
    return Measurement(RB, pred.z + [dr, db], np.diag([0.05**2, 0.01**2]), label=label)


@pytest.mark.parametrize("probability", [0.99, 0.999])
def test_gate_refuses_exactly_the_pairings_beyond_the_quantile(probability):
    st, fid = one_landmark()
    ekf = Ekf(st)
    bound = chi2.ppf(probability, 2)
    assoc = KnownAssociation(AssociationConfig(known_gate_probability=probability))
    rng = np.random.default_rng(3)
    inside = outside = 0
    for _ in range(60):
        m = reading(st, fid, rng.normal(0, 0.4), rng.normal(0, 0.25))
        d2 = direct_nis(st, fid, m)
        if abs(d2 - bound) < 1e-6 * bound:
            continue
        h = assoc.associate(ekf, [m])
        if d2 <= bound:
            inside += 1
            assert [p.feature_id for p in h.pairings] == [fid] and h.outliers == ()
            assert h.joint_nis == pytest.approx(d2, rel=1e-9)
        else:
            outside += 1
            assert h.pairings == () and h.outliers == (0,)
            # a misread label must not become a second feature of that label
            assert h.unpaired == (0,) and h.gated == frozenset({0})
    assert inside > 5 and outside > 5  # both branches exercised
    assert assoc.counts == {"paired": inside, "outliers": outside}


def test_landmark_behind_the_robot_is_an_outlier_and_the_rest_of_the_batch_pairs():
    st, fid = one_landmark()
    fid2 = st.add(EntityKind.FEATURE, np.array([2.0, -3.0]), {}, np.diag([0.05, 0.05]),
                  ftype="point", label=8)
    ekf = Ekf(st)
    good = reading(st, fid, 0.05, 0.005)
    misread = reading(st, fid2, 0.0, 2.8, label=8)  # the barcode of 8 read off a landmark behind
    new = Measurement(RB, [3.0, 0.4], np.diag([0.05**2, 0.01**2]), label=11)
    h = KnownAssociation(AssociationConfig(known_gate_probability=0.999)).associate(
        ekf, [good, misread, new])
    assert [p.feature_id for p in h.pairings] == [fid]
    assert h.outliers == (1,) and h.unpaired == (1, 2) and h.gated == frozenset({1})
    assert (h.joint_nis, h.dof) == pytest.approx(joint_nis(ekf, [Pairing(good, fid)]))
    # without the gate the misread label is taken as true
    ungated = KnownAssociation().associate(ekf, [good, misread, new])
    assert [p.feature_id for p in ungated.pairings] == [fid, fid2] and ungated.outliers == ()


@pytest.mark.parametrize("bad", [1.0, -0.1, 1.5, True, "0.99"])
def test_gate_probability_must_be_off_or_a_probability(bad):
    with pytest.raises(ConfigError) as e:
        AssociationConfig(known_gate_probability=bad)
    assert e.value.key == "known_gate_probability"


# ----------------------------------------------------------------------------- run loop
def _sparse_sightings(label_of: int | None) -> list:
    """A robot at rest that sees one landmark at 1 s and again at 30 s (beyond any
    provisional window), with velocity events in between."""
    from cmlkernel.types import Detections, Velocity

    R = np.diag([0.05**2, 0.01**2])
    events: list = []
    t = 0.0
    for k in range(40):
        t = float(k + 1)
        events.append(Velocity(v=0.0, omega=0.0, dt=1.0, cov=np.diag([1e-4, 1e-4]), time=t))
        if t in (1.0, 30.0):
            m = Measurement(RB, np.array([3.0, 0.2]), R, time=t, label=label_of)
            events.append(Detections(time=t, measurements=(m,)))
    return events


@pytest.mark.parametrize("association", ["known", "nn"])
def test_known_association_is_not_pruned_as_provisional(association):
    from cmlkernel.pipeline import FilterConfig
    from sensors.logs.command import ProvisionalConfig, RunOptions, detections, run_events

    options = RunOptions(provisional=ProvisionalConfig(min_observations=3, window=10.0))
    res = run_events(iter(_sparse_sightings(5)), FilterConfig(association=association),
                     options, detections)
    if association == "known":  # one feature, paired again at 30 s
        assert res.removed_features == 0 and len(res.cml.state.features()) == 1
        assert res.pairings == [(5, 5)]
    else:  # the provisional rule removes the unconfirmed feature
        assert res.removed_features >= 1 and len(res.cml.state.features()) == 0


def test_real_robot3_barcodes_with_the_gate(real_data, tmp_path):
    """UTIAS dataset 6, robot 3, the barcodes as association: four readings of the barcode
    of subject 20 come off a landmark behind the robot (about 268 s); taken as true they
    break the run (ATE about 2.1 m). The packaged gate refuses them and the run stays near
    the localization floor."""
    import json

    from cmlkernel.cli import main

    d = real_data / "utias_mrclam" / "MRCLAM_Dataset6"
    if not (d / "Barcodes.dat").exists():
        pytest.skip(f"UTIAS MRCLAM dataset 6 not found in {d}")
    cfg = tmp_path / "known.yaml"
    cfg.write_text("filter:\n  association: known\n")
    out = tmp_path / "r3"
    assert main(["run", "--dataset", "utias", "--robot", "3", "--data-dir", str(real_data),
                 "--config", str(cfg), "--out", str(out), "--no-progress", "--no-plot"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["known_association"]["outliers"] >= 4
    assert s["known_association"]["paired"] > 3000
    assert s["provisional_features_removed"] == 0
    assert s["ate_rmse_m"] < 0.3
