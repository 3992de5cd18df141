"""Superpixels per camera image (SLIC, imported VFM masks, the simulated VFM) and the
superpoints they induce on the LiDAR points."""
from .kinds import SUPERPIXEL_KINDS, superpixel_maps
from .slic import slic_superpixels
from .superpoints import SuperpixelSet, superpoints
from .vfm_import import decode_rle, panoptic_to_ids, sam_masks_to_ids

__all__ = ["SUPERPIXEL_KINDS", "superpixel_maps", "slic_superpixels", "SuperpixelSet", "superpoints", "decode_rle",
           "panoptic_to_ids", "sam_masks_to_ids"]
