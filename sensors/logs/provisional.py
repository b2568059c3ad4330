"""Provisional features: immediate initialization with the features that are not seen
again removed (spurious detections of a laser log's clusters and segments).

A new feature is provisional until it has been paired ``min_observations`` times; one
still provisional ``window`` seconds after its creation is removed from the state
(marginalized) by the pipeline, as the :class:`ProvisionalInitializer`'s prune decision.
"""

from __future__ import annotations

from collections.abc import Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Any

from cmlkernel.pipeline import ImmediateInitializer
from cmlkernel.stages import Decisions, Initializer, Removal, StepView
from cmlkernel.types import Measurement


@dataclass(frozen=True)
class ProvisionalConfig:
    """Pruning of features that are not seen again (spurious detections).

    A new feature is provisional until it has been paired ``min_observations`` times;
    one still provisional ``window`` seconds after its creation is removed from the state.

    Attributes:
        min_observations: pairings that confirm a feature (0 disables pruning; no pruning
            with known association, where a feature is its label's landmark).
        window: seconds a provisional feature has to collect them.
    """

    min_observations: int = 0
    window: float = 5.0


class ProvisionalInitializer:
    """An :class:`~cmlkernel.stages.Initializer`: the decisions of ``base`` (default
    immediate), with new features removed again when they are not confirmed by
    ``min_observations`` pairings within ``window`` seconds.

    Args:
        config: the pruning rule.
        base: the initializer that creates features (default immediate).
    """

    def __init__(self, config: ProvisionalConfig, base: Initializer | None = None):
        self.config = config
        self.base: Initializer = base if base is not None else ImmediateInitializer()
        self.pending: dict[int, float] = {}
        self.removed = 0
        #: labels of the removed features (to score pairings made before their removal)
        self.removed_labels: dict[int, int | None] = {}

    @property
    def buffers_ambiguous(self) -> bool:
        return self.base.buffers_ambiguous

    def decide(self, view: StepView, measurements: Sequence[Measurement],
               unpaired: Sequence[int], gated: AbstractSet[int] = frozenset()
               ) -> Decisions[list[int]]:
        new = yield from self.base.decide(view, measurements, unpaired, gated)
        if self.config.min_observations > 0:
            for fid in new:
                self.pending[fid] = view.time
        return new

    def prune(self, view: StepView) -> Removal | None:
        """The base initializer's removals and the provisional features whose window
        has passed."""
        base = self.base.prune(view)
        ids = list(base.ids) if base is not None else []
        if not self.pending:
            return base
        s = view.state
        drop = []
        for fid, born in list(self.pending.items()):
            if fid not in s:
                del self.pending[fid]
                continue
            if s.entity(fid).info.get("observations", 0) >= self.config.min_observations:
                del self.pending[fid]
            elif view.time - born > self.config.window:
                drop.append(fid)
                del self.pending[fid]
        if not drop:
            return base
        for fid in drop:
            self.removed_labels[fid] = s.entity(fid).label
        self.removed += len(drop)
        return Removal(tuple(ids + drop), "provisional features not confirmed")

    def summary(self) -> dict[str, Any]:
        """The base initializer's figures for ``summary.json`` (none when it has none)."""
        fn = getattr(self.base, "summary", None)
        return dict(fn()) if callable(fn) else {}


__all__ = ["ProvisionalConfig", "ProvisionalInitializer"]
