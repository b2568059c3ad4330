"""Known, nearest-neighbour and sequential-compatibility nearest-neighbour association.

Nearest-neighbour gating (paper 001, section 1) pairs each measurement with the closest
feature in Mahalanobis distance inside its individual gate. It judges every pairing on its
own, so it fails when features are close together (a measurement gates with several) or
when the robot's pose error shifts every predicted measurement the same way (every
pairing is individually plausible but the set is not); the sequential variant (SCNN) adds
the joint test against the pairings already made, which still commits greedily.
"""

from __future__ import annotations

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
from cmlkernel.types import Measurement, Pairing

if TYPE_CHECKING:
    from cmlkernel.stages import FilterReader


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


class KnownAssociation:
    """Pairs each measurement with the feature whose entity ``label`` equals the
    measurement's ``label`` (simulation truth, barcodes). Unlabeled measurements have no
    true feature: they are left unpaired and reported in ``gated`` so that they do not
    become features. Labels not in the map are unpaired (new features).

    Args:
        config: association parameters (only kept for the record).
    """

    def __init__(self, config: AssociationConfig | None = None):
        self.config = config or AssociationConfig()

    def associate(
        self,
        ekf: FilterReader,
        measurements: Sequence[Measurement],
        candidates: Sequence[int] | None = None,
    ) -> Hypothesis:
        validate_measurements(measurements)
        state = ekf.state
        ents = state.features() if candidates is None else [state.entity(c) for c in candidates]
        by_label = {e.label: e.id for e in ents if e.label is not None}
        pairings: list[Pairing] = []
        unpaired: list[int] = []
        for i, m in enumerate(measurements):
            fid = by_label.get(m.label) if m.label is not None else None
            if fid is None:
                unpaired.append(i)
            else:
                pairings.append(Pairing(m, fid))
        nis, dof = joint_nis(ekf, pairings)
        gated = frozenset(i for i in unpaired if measurements[i].label is None)
        return Hypothesis(tuple(pairings), tuple(unpaired), gated, nis, dof, len(measurements))

    def __repr__(self) -> str:
        return f"KnownAssociation({self.config})"
