"""Deletion of features the sensors should see and do not (paper 001 keeps only confirmed
features: a feature whose predicted observations keep failing is spurious or gone).

At every step with measurements, a feature has a *chance* when it is predicted well inside
the view of a sensor that reported in that step: its type's ``in_view`` accepts it for the
range shrunk by ``margin`` metres and the field of view narrowed on each side by the
robot's heading uncertainty (``heading_sigmas`` sigma), the range and field of view read
from the measurements' ``attrs`` (``max_range`` m, ``fov`` rad). A chance without a pairing
is a miss; ``misses`` misses in a row delete the feature (a pairing resets the count).
Features created in the step have no chance yet, nor ever features of a type that keeps
the base class's ``in_view`` (which accepts everything: such a type cannot say what is in
view). A sensor that reports nothing in a step
gives no chance (its view is not known), so a silent sensor never deletes.

:class:`FeatureDeletion` only decides; :meth:`cmlkernel.pipeline.Cml.step` removes the
features through :meth:`cmlkernel.state.State.remove` (marginalization).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Hashable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from cmlkernel import geometry as geo
from cmlkernel.config import require
from cmlkernel.feature import FeatureType
from cmlkernel.types import Measurement

if TYPE_CHECKING:
    from cmlkernel.stages import StateReader

@dataclass
class DeletionConfig:
    """The filter's ``deletion`` key.

    Attributes:
        misses: misses in a row that delete a feature; 0 (the default) turns deletion
            off. It is off by default with every association method, known included:
            ``in_view`` ignores occlusion, so in a world of walls a feature hidden
            behind another is a miss (a simulated URG corridor loop with JCBB lost 2 of
            its 8 walls with 8 misses).
        margin: the range test keeps features at least this far (m) inside the range.
        heading_sigmas: the field of view is narrowed on each side by this many sigma of
            the robot's heading.
    """

    misses: int = 0
    margin: float = 1.0
    heading_sigmas: float = 3.0

    def __post_init__(self) -> None:
        require(self.misses >= 0, "misses",
                f"must be >= 0 (0: off), got {self.misses}")
        require(self.margin >= 0, "margin", f"must be >= 0, got {self.margin}")
        require(self.heading_sigmas >= 0, "heading_sigmas", "must be >= 0")


class FeatureDeletion:
    """Counts consecutive misses per feature and names the features to delete."""

    def __init__(self, config: DeletionConfig):
        self.config = config
        self.misses = config.misses
        self._count: dict[int, int] = {}
        #: features deleted so far
        self.deleted = 0

    @property
    def enabled(self) -> bool:
        return self.misses > 0

    def decide(self, state: StateReader, measurements: Sequence[Measurement],
               paired: Collection[int], new: Collection[int]) -> list[int]:
        """Ids of the features to delete after a step with ``measurements``, given the
        ids ``paired`` in it and the ids ``new`` created in it."""
        if not self.enabled or not measurements:
            return []
        views: dict[tuple[bytes, Hashable], tuple[Measurement, float, float]] = {}
        for m in measurements:
            attrs = m.attrs or {}
            if "max_range" in attrs and "fov" in attrs:
                views.setdefault((m.sensor.tobytes(), m.kind),
                                 (m, float(attrs["max_range"]), float(attrs["fov"])))
        if not views:
            return []
        heading_sigma = math.sqrt(max(float(state.cov_at(2, 2)), 0.0))
        narrow = 2.0 * self.config.heading_sigmas * heading_sigma
        by_type: dict[str, list[int]] = {}
        for e in state.features():
            if e.id not in new:
                by_type.setdefault(str(e.ftype), []).append(e.id)
        chances: set[int] = set()
        robot = state.robot.copy()
        for ids in by_type.values():
            ft = state.entity(ids[0]).feature_type()
            if type(ft).in_view is FeatureType.in_view:
                continue  # the type cannot say what is in view: never a chance
            ents = [state.entity(i) for i in ids]
            X = state.mean[np.array([e.offset for e in ents])[:, None] + np.arange(ents[0].dim)]
            mask = np.zeros(len(ids), dtype=bool)
            for m, max_range, fov in views.values():
                if m.kind not in ft.measurement_kinds:
                    continue
                r = max_range - self.config.margin
                f = min(fov, 2.0 * math.pi) - narrow
                if r <= 0 or f <= 0:
                    continue
                sp = geo.compose(robot, m.sensor)
                mask |= np.asarray(ft.in_view(sp, X, r, f, 0.0), dtype=bool)
            chances.update(i for i, k in zip(ids, mask, strict=True) if k)
        out = []
        for fid in list(self._count):
            if fid not in state:
                del self._count[fid]
        for fid in chances:
            if fid in paired:
                self._count.pop(fid, None)
                continue
            c = self._count.get(fid, 0) + 1
            if c >= self.misses:
                out.append(fid)
                self._count.pop(fid, None)
            else:
                self._count[fid] = c
        for fid in paired:
            self._count.pop(fid, None)
        self.deleted += len(out)
        return sorted(out)
