"""Frames, data sources, projection and the on-disk cache."""
from .frame import Camera, Frame
from .sources import load_source

__all__ = ["Camera", "Frame", "load_source"]
