"""Pictures: camera overlays and bird's-eye views."""
from .draw import bev, camera_overlay, id_colours, depth_colours

__all__ = ["bev", "camera_overlay", "id_colours", "depth_colours"]
