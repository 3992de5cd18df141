"""The frame contract and the sources that yield frames: the embedded procedural scenes and the
readers of real datasets; the point -> pixel projection (Eq. 1)."""
from .frame import Boxes, Camera, Frame
from .sources import load_source

__all__ = ["Boxes", "Camera", "Frame", "load_source"]
