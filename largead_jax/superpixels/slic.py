"""SLIC superpixels with SLidR's parameters."""
import numpy as np
from skimage.segmentation import slic

from ..defaults import SLIC


def slic_superpixels(image: np.ndarray, n_segments: int = SLIC["n_segments"], compactness: float = SLIC["compactness"],
                     sigma: float = SLIC["sigma"]) -> np.ndarray:
    """(H, W) int32 ids 0..M-1 (every pixel covered). SLIC may return more than n_segments."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
        raise ValueError(f"SLIC needs an (H, W, 3) image, got {img.shape}")
    seg = slic(img, n_segments=n_segments, compactness=compactness, sigma=sigma, start_label=0)
    # relabel to consecutive ids: slic can skip labels after its connectivity step
    _, ids = np.unique(seg, return_inverse=True)
    return ids.reshape(seg.shape).astype(np.int32)
