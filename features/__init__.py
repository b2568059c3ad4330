"""Built-in feature types of cmlkernel. Importing this package registers them."""

from features.line import LineFeature
from features.point import PointFeature
from features.region import RegionFeature

__all__ = ["LineFeature", "PointFeature", "RegionFeature"]
