"""Known, nearest-neighbour and sequential-compatibility nearest-neighbour association.

Nearest-neighbour gating (paper 001, section 1) pairs each measurement with the closest
feature in Mahalanobis distance inside its individual gate. It judges every pairing on its
own, so it fails when features are close together (a measurement gates with several) or
when the robot's pose error shifts every predicted measurement the same way (every
pairing is individually plausible but the set is not); the sequential variant (SCNN) adds
the joint test against the pairings already made, which still commits greedily.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import TYPE_CHECKING

from cmlkernel.association.base import (
    AssociationConfig,
    ChiSquareTable,
    Hypothesis,
    validate_measurements,
)
from cmlkernel.association.compatibility import (
    Compatibility,
    JointCompatibility,
    candidate_features,
    gated_pairs,
    hypothesis_from,
    individual_compatibility,
    joint_nis,
)
from cmlkernel.state import EntityKind
from cmlkernel.types import Measurement, Pairing

if TYPE_CHECKING:
    from cmlkernel.stages import FilterReader, StateReader


class GatedAssociator:
    """Common part of the gating associators: validation, the view pre-filter and the
    individual compatibility of the batch.

    Args:
        config: association parameters (defaults of :class:`AssociationConfig`).
    """

    def __init__(self, config: AssociationConfig | None = None):
        self.config = config or AssociationConfig()
        self.chi2 = ChiSquareTable(self.config.gate_probability)
        self.near_chi2 = ChiSquareTable(self.config.new_feature_probability)

    def compatibility(
        self, ekf: FilterReader, measurements: Sequence[Measurement],
        candidates: Sequence[int] | None,
    ) -> Compatibility:
        """Validated individual compatibility of ``measurements`` with the candidates."""
        validate_measurements(measurements)
        feats = candidate_features(ekf, measurements, candidates, self.config)
        return individual_compatibility(ekf, measurements, feats, self.chi2, self.near_chi2)

    def joint(self, ekf: FilterReader, compat: Compatibility) -> JointCompatibility:
        """The incremental joint test over every pair inside the new-feature gate."""
        return JointCompatibility(ekf, compat, gated_pairs(compat), self.chi2)

    def associate(
        self,
        ekf: FilterReader,
        measurements: Sequence[Measurement],
        candidates: Sequence[int] | None = None,
    ) -> Hypothesis:
        """Pair ``measurements`` with the candidate features (see :class:`Associator`)."""
        if not measurements:
            return Hypothesis()
        compat = self.compatibility(ekf, measurements, candidates)
        if not compat.near.any():  # nothing near any feature: every measurement is new
            return Hypothesis(unpaired=tuple(range(len(measurements))))
        return self.solve(self.joint(ekf, compat))

    def solve(self, jc: JointCompatibility) -> Hypothesis:
        """The hypothesis of this method over the candidate pairings of ``jc``."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config})"


class NearestNeighbour(GatedAssociator):
    """Greedy nearest neighbour: individually compatible pairs are taken in increasing
    Mahalanobis distance, each measurement and (with ``unique_features``) each feature at
    most once. No joint test; the reported joint NIS is that of the result."""

    def solve(self, jc: JointCompatibility) -> Hypothesis:
        compat = jc.compat
        order = sorted((q for q in range(jc.n_pairs) if compat.gate[jc.pairs[q]]),
                       key=lambda q: compat.d2[jc.pairs[q]])
        used_m: set[int] = set()
        used_f: set[int] = set()
        chosen = []
        for q in order:
            i, j = jc.pairs[q]
            if i in used_m or (self.config.unique_features and j in used_f):
                continue
            chosen.append(q)
            used_m.add(i)
            used_f.add(j)
        return hypothesis_from(compat, jc, chosen, len(order))


def sequential_compatibility(
    jc: JointCompatibility, order: Sequence[int], unique_features: bool
) -> tuple[list[int], int]:
    """SCNN over ``jc``: each measurement in ``order`` takes its individually nearest
    candidate that keeps the hypothesis jointly compatible.

    Returns:
        the pairing indices chosen and the number of joint tests made.
    """
    compat = jc.compat
    used: set[int] = set()
    tests = 0
    jc.reset()
    for i in order:
        for j in compat.candidates(i):
            if unique_features and j in used:
                continue
            tests += 1
            if jc.push(jc.index[(i, j)]):
                used.add(j)
                break
    return jc.hypothesis, tests


class SequentialCompatibilityNN(GatedAssociator):
    """Sequential compatibility nearest neighbour (SCNN): measurements in batch order, each
    paired with its nearest individually compatible feature that passes the joint
    chi-square test together with the pairings already made, or left unpaired."""

    def solve(self, jc: JointCompatibility) -> Hypothesis:
        hyp, tests = sequential_compatibility(jc, range(len(jc.compat.measurements)),
                                              self.config.unique_features)
        return hypothesis_from(jc.compat, jc, hyp, tests)


class _LabelIndex:
    """``label -> feature id`` of a state, kept in step: features appended since the last
    look are added (a later feature with a label takes it over, as in storage order);
    rebuilt after a removal or a restart (``State.layout_version``)."""

    def __init__(self) -> None:
        self.by_label: dict[int, int] = {}
        self.seen_next = 1
        self.layout = -1

    def sync(self, state: StateReader) -> dict[int, int]:
        if state.layout_version != self.layout:
            self.by_label = {e.label: e.id for e in state.features() if e.label is not None}
            self.layout = state.layout_version
        elif state.next_id != self.seen_next:
            for i in range(self.seen_next, state.next_id):
                if i in state:
                    e = state.entity(i)
                    if e.kind is EntityKind.FEATURE and e.label is not None:
                        self.by_label[e.label] = e.id
        self.seen_next = state.next_id
        return self.by_label


_LABELS: weakref.WeakKeyDictionary[object, _LabelIndex] = weakref.WeakKeyDictionary()


def label_index(state: StateReader) -> dict[int, int]:
    """``label -> feature id`` over the features of ``state`` (the last in storage order
    for a label held twice), maintained incrementally across calls: O(new features) a
    step instead of a pass over the map."""
    idx = _LABELS.get(state.token)  # the same index through every view of the state
    if idx is None:
        idx = _LABELS[state.token] = _LabelIndex()
    return idx.sync(state)


class KnownAssociation:
    """Pairs each measurement with the feature whose entity ``label`` equals the
    measurement's ``label`` (simulation truth, barcodes). Unlabeled measurements have no
    true feature: they are left unpaired and reported in ``gated`` so that they do not
    become features. Labels not in the map are unpaired (new features).

    A real sensor misreads labels now and then (a barcode read off a landmark behind the
    robot); one such pairing, taken as true, moves the robot by the whole error. With
    ``config.known_gate_probability`` set, every pairing by label must also pass the
    individual chi-square gate of that probability (its NIS against the step's prior,
    dof = measurement size); those that do not are outliers: unpaired, ``gated`` (the
    label's feature exists, so no second feature is made) and reported in
    ``Hypothesis.outliers``. :attr:`counts` totals ``paired`` and ``outliers`` over the
    calls.

    Args:
        config: association parameters (``known_gate_probability``; the rest is only
            kept for the record).
    """

    def __init__(self, config: AssociationConfig | None = None):
        self.config = config or AssociationConfig()
        p = self.config.known_gate_probability
        self.chi2 = ChiSquareTable(p) if p > 0 else None
        self.counts = {"paired": 0, "outliers": 0}

    def associate(
        self,
        ekf: FilterReader,
        measurements: Sequence[Measurement],
        candidates: Sequence[int] | None = None,
    ) -> Hypothesis:
        validate_measurements(measurements)
        state = ekf.state
        if candidates is None:
            by_label = label_index(state)
        else:
            ents = [state.entity(c) for c in candidates]
            by_label = {e.label: e.id for e in ents if e.label is not None}
        pairings: list[Pairing] = []
        unpaired: list[int] = []
        outliers: list[int] = []
        for i, m in enumerate(measurements):
            fid = by_label.get(m.label) if m.label is not None else None
            if fid is None:
                unpaired.append(i)
                continue
            pairing = Pairing(m, fid)
            if self.chi2 is not None:
                d2, dof = joint_nis(ekf, [pairing])
                if not d2 <= self.chi2(dof):
                    outliers.append(i)
                    unpaired.append(i)
                    continue
            pairings.append(pairing)
        nis, dof = joint_nis(ekf, pairings)
        gated = frozenset(i for i in unpaired if measurements[i].label is None) | set(outliers)
        self.counts["paired"] += len(pairings)
        self.counts["outliers"] += len(outliers)
        return Hypothesis(tuple(pairings), tuple(unpaired), gated, nis, dof, len(measurements),
                          outliers=tuple(outliers))

    def __repr__(self) -> str:
        return f"KnownAssociation({self.config})"
