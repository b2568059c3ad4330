"""The laser front end: one :class:`~sensors.laser.Scan` -> line and point measurements.

Trunks and pillars are detected first (:mod:`sensors.extract.trees`); their beams are
then left out of the segment extraction (:mod:`sensors.extract.segments`), so a pillar is
never also fitted as a short wall. Every measurement carries the scanner's range and field
of view in ``attrs`` (``max_range``, ``fov``), which association uses for its view
pre-filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cmlkernel.types import Detections, Measurement
from sensors.extract.segments import SegmentExtractor, SegmentExtractorConfig
from sensors.extract.trees import TreeExtractor, TreeExtractorConfig
from sensors.laser import Scan


@dataclass(frozen=True)
class LaserFrontEndConfig:
    """What the front end extracts.

    Attributes:
        lines: extract line segments.
        trees: detect trunks/pillars as point (range-bearing) measurements. Off by
            default: indoors the convex corner of a box passes for a trunk, and the centre
            it implies moves with the viewpoint; turn it on for trees and pillars.
        segments: the segment extractor's parameters.
        tree: the tree detector's parameters.
    """

    lines: bool = True
    trees: bool = False
    segments: SegmentExtractorConfig = field(default_factory=SegmentExtractorConfig)
    tree: TreeExtractorConfig = field(default_factory=TreeExtractorConfig)


class LaserFrontEnd:
    """Turns scans into :class:`~cmlkernel.types.Detections`.

    Args:
        config: :class:`LaserFrontEndConfig`.
    """

    def __init__(self, config: LaserFrontEndConfig | None = None):
        self.config = config or LaserFrontEndConfig()
        self._segments = SegmentExtractor(self.config.segments)
        self._trees = TreeExtractor(self.config.tree)

    def measurements(self, scan: Scan,
                     labels: NDArray[np.int64] | None = None) -> list[Measurement]:
        """Line measurements then point measurements of one scan (none when every return
        is invalid). ``labels`` are optional per-beam truth labels (simulation)."""
        c = self.config
        view = {"max_range": float(scan.max_range) if math.isfinite(scan.max_range)
                else math.inf,
                "fov": float(scan.angles[-1] - scan.angles[0]) if len(scan) > 1 else 0.0}
        out: list[Measurement] = []
        exclude = None
        trunks = self._trees.trunks(scan, labels) if c.trees else []
        if trunks:
            exclude = np.zeros(len(scan), dtype=bool)
            for t in trunks:
                exclude[t.beams[0]:t.beams[1] + 1] = True
        if c.lines:
            out.extend(s.to_measurement(scan, view)
                       for s in self._segments.segments(scan, labels, exclude))
        out.extend(t.to_measurement(scan, view) for t in trunks)
        return out

    def process(self, scan: Scan, labels: NDArray[np.int64] | None = None) -> Detections:
        """:meth:`measurements` wrapped as the scan's :class:`~cmlkernel.types.Detections`."""
        return Detections(scan.time, tuple(self.measurements(scan, labels)), scan.sensor_id)
