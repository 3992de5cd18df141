"""A BEV panel of one scan under each corruption (one level), coloured by label; points that the
corruption made up (ignore label) in white, so fog / snow scatter and crosstalk stand out."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..data.synthetic.classes import PALETTE
from ..defaults import ROBO3D_SEED
from ..downstream.corruptions import CORRUPTIONS, LEVELS, SourceInfo, corrupt
from .draw import bev, save_png


def corruption_panel(frame, path, level: int = 2, info: SourceInfo = SourceInfo(), seed: int = ROBO3D_SEED,
                     palette=PALETTE, size: int = 420, extent: float = 40.0) -> Path:
    tiles = []
    for name in ("clean",) + tuple(CORRUPTIONS):
        f = frame if name == "clean" else corrupt(frame, name, level, seed=seed, info=info)
        col = palette[np.clip(f.labels, 0, len(palette) - 1)].copy()
        col[f.labels == 0] = (255, 255, 255)
        img = bev(f.points, col, extent=extent, size=size, dot=1)
        title = name if name == "clean" else f"{name} ({LEVELS[level]})"
        cv2.putText(img, f"{title}: {len(f.points)} pts", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(img)
    rows = [np.concatenate(tiles[i:i + 3], axis=1) for i in range(0, 9, 3)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_png(path, np.concatenate(rows, axis=0))
    return path
