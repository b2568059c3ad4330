"""How simulated runs count false pairings: a mapped feature stands for the true feature
most of its support comes from, duplicates and clutter-born features pair falsely."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

import features  # noqa: F401  - registers the feature types
from cmlkernel.pipeline import MappedFeature, StepReport
from cmlkernel.types import Measurement, MeasurementKind, Pairing
from sensors.sim.run import AssociationCounts
from sensors.sim.world import World, WorldConfig

RB = MeasurementKind.RANGE_BEARING


@dataclass
class _Ent:
    id: int
    label: int | None
    ftype: str = "point"
    info: dict[str, Any] = field(default_factory=dict)


class _State:
    def __init__(self) -> None:
        self.ents: dict[int, _Ent] = {}

    def features(self) -> list[_Ent]:
        return list(self.ents.values())

    def entity(self, fid: int) -> _Ent:
        return self.ents[fid]

    def __contains__(self, fid: object) -> bool:
        return fid in self.ents


class _Cml:
    def __init__(self) -> None:
        self.state = _State()


class _Run:
    """Drives :meth:`AssociationCounts.add` step by step, as :func:`simulate` does."""

    def __init__(self, world: World | None = None) -> None:
        self.cml = _Cml()
        self.counts = AssociationCounts(world=world)
        self.k = 0

    def step(self, pairs: list[tuple[int | None, int]] = (), new: list[tuple[int, int | None]]
             = (), batch: list[tuple[int | None, int]] = (), remove: list[int] = ()) -> None:
        """``pairs``: (measurement label, feature id); ``new``: (feature id, label) born
        this step; ``batch``: a delayed initializer's pairings with new features."""
        self.k += 1
        before = self.counts.mapped(self.cml)
        for fid in remove:
            del self.cml.state.ents[fid]
        for fid, lab in new:
            self.cml.state.ents[fid] = _Ent(fid, lab)

        def pairing(lab: int | None, fid: int) -> Pairing:
            return Pairing(Measurement(RB, np.array([5.0, 0.0]), np.eye(2) * 0.01, label=lab),
                           fid)

        ps = tuple(pairing(lab, fid) for lab, fid in pairs)
        bs = tuple(pairing(lab, fid) for lab, fid in batch)
        rep = StepReport(self.k, 0.2 * self.k, len(ps), ps, tuple(f for f, _ in new), None,
                         None, {}, bs)
        self.counts.add(self.cml, rep, [p.measurement for p in ps], before)


def _world() -> World:
    cfg = WorldConfig(landmarks=[(5.0, 0.0), (5.0, 0.6), (9.0, 2.0)])
    return World.build(cfg, np.random.default_rng(0))


def test_a_feature_that_moved_to_its_cluster_mate_stands_for_the_mate():
    run = _Run(_world())
    run.step(new=[(10, 0)])  # created from landmark 0's return
    run.step(pairs=[(1, 10)])  # landmark 1 (the mate) from then on
    for _ in range(6):
        run.step(pairs=[(1, 10)])
    run.step(new=[(11, 0)])  # landmark 0 mapped again, after the swap
    for _ in range(4):
        run.step(pairs=[(0, 11), (1, 10)])
    c = run.counts
    assert c.represents(10) == c.feature_key("point", 1)
    assert c.represents(11) == c.feature_key("point", 0)
    assert not c.is_duplicate(10) and not c.is_duplicate(11)
    assert (c.true_pairings, c.false_pairings, c.duplicate_pairings) == (15, 0, 0)
    # against the labels the features were created with, every mate pairing is false
    assert c.label_false_pairings == 11
    mapped = [MappedFeature(f, "point", np.zeros(2), np.eye(2), None, lab, 0)
              for f, lab in ((10, 0), (11, 0))]
    assert c.map_counts(mapped) == {"mapped_true": 2, "spurious": 0, "duplicate": 0}


def test_the_pairings_that_dragged_a_feature_away_are_the_false_ones():
    run = _Run(_world())
    run.step(new=[(10, 0)])
    for _ in range(3):
        run.step(pairs=[(0, 10)])
    for _ in range(2):  # then its mate's returns
        run.step(pairs=[(1, 10)])
    c = run.counts
    assert c.represents(10) == c.feature_key("point", 0)
    assert (c.true_pairings, c.false_pairings) == (3, 2)


def test_a_second_feature_of_one_landmark_at_the_same_time_is_a_duplicate():
    run = _Run(_world())
    run.step(new=[(10, 2)])
    for _ in range(5):
        run.step(pairs=[(2, 10)])
    run.step(new=[(11, 2)])  # the map doubles landmark 2
    for _ in range(3):
        run.step(pairs=[(2, 11)])
    c = run.counts
    assert c.is_duplicate(11) and not c.is_duplicate(10)
    assert (c.true_pairings, c.false_pairings, c.duplicate_pairings) == (5, 3, 3)
    mapped = [MappedFeature(f, "point", np.zeros(2), np.eye(2), None, 2, 0) for f in (10, 11)]
    assert c.map_counts(mapped) == {"mapped_true": 1, "spurious": 0, "duplicate": 1}


def test_a_feature_mapped_again_after_the_first_was_removed_is_no_duplicate():
    run = _Run(_world())
    run.step(new=[(10, 2)])
    run.step(pairs=[(2, 10)])
    run.step(remove=[10])
    run.step(new=[(11, 2)])
    run.step(pairs=[(2, 11)])
    c = run.counts
    assert not c.is_duplicate(11)
    assert (c.true_pairings, c.false_pairings) == (2, 0)


def test_a_feature_born_from_clutter_and_fed_by_clutter_pairs_falsely():
    run = _Run(_world())
    run.step(new=[(10, None)])
    run.step(pairs=[(None, 10)])
    run.step(pairs=[(None, 10)])
    run.step(pairs=[(0, 10)])  # one real return does not make it landmark 0's
    c = run.counts
    assert c.represents(10) is None
    assert (c.true_pairings, c.false_pairings) == (0, 3)
    assert c.spurious_as_features == 1
    # clutter paired with a real feature is false too
    run.step(new=[(11, 1)])
    run.step(pairs=[(1, 11), (None, 11)])
    assert (c.true_pairings, c.false_pairings) == (1, 4)


def test_a_delayed_feature_grouped_from_two_landmarks_stands_for_the_majority():
    run = _Run(_world())
    # created with the first member's label (1), most of its members are landmark 0's
    run.step(new=[(10, 1)], batch=[(1, 10), (0, 10), (0, 10), (0, 10)])
    run.step(pairs=[(0, 10)])
    c = run.counts
    assert c.represents(10) == c.feature_key("point", 0)
    assert (c.batch_true_pairings, c.batch_false_pairings) == (3, 1)
    assert (c.true_pairings, c.false_pairings) == (1, 0)
    d = c.as_dict()
    assert d["batch_false_pairings"] == 1 and d["false_pairings"] == 0
    assert set(d) >= {"duplicate_pairings", "label_false_pairings"}


def test_ties_go_to_the_label_a_feature_was_created_with():
    run = _Run(_world())
    run.step(new=[(10, 0)])
    run.step(pairs=[(1, 10)])
    c = run.counts
    assert c.represents(10) == c.feature_key("point", 0)
    assert c.false_pairings == 1
