"""Scan-matching SLAM baseline (paper 002): distance transform + Nelder-Mead simplex with
overlap prediction, and ICP (point-to-point, point-to-line) for comparison.

Modules: :mod:`~sensors.scanmatch.grid` (obstacle grid, distance transform, occupancy
map), :mod:`~sensors.scanmatch.dt_simplex` (the paper's matcher),
:mod:`~sensors.scanmatch.prediction` (overlap prediction), :mod:`~sensors.scanmatch.icp`,
:mod:`~sensors.scanmatch.slam` (the loop) and :mod:`~sensors.scanmatch.command`
(``cml scanmatch``).
"""

from sensors.scanmatch.dt_simplex import CostKind, DtSimplexConfig, DtSimplexMatcher
from sensors.scanmatch.grid import DistanceGrid, GridConfig, OccupancyConfig, OccupancyGrid
from sensors.scanmatch.icp import IcpConfig, IcpMatcher, IcpVariant
from sensors.scanmatch.prediction import (
    PredictionConfig,
    PredictionMode,
    ScannerView,
    predict_overlap,
)
from sensors.scanmatch.result import MatchResult, MatchStatus
from sensors.scanmatch.slam import LocalMapConfig, Method, ScanMatchConfig, ScanMatchSlam

__all__ = [
    "CostKind",
    "DistanceGrid",
    "DtSimplexConfig",
    "DtSimplexMatcher",
    "GridConfig",
    "IcpConfig",
    "IcpMatcher",
    "IcpVariant",
    "LocalMapConfig",
    "MatchResult",
    "MatchStatus",
    "Method",
    "OccupancyConfig",
    "OccupancyGrid",
    "PredictionConfig",
    "PredictionMode",
    "ScanMatchConfig",
    "ScanMatchSlam",
    "ScannerView",
    "predict_overlap",
]
