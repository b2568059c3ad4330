"""Built-in feature types of cmlkernel. Importing this package registers them."""

from features.point import PointFeature

__all__ = ["PointFeature"]
