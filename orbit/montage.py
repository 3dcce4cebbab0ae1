"""A contact sheet of an exploration space: every view with its box, azimuth and visibility.

The quickest way for a person to check a scene or a recorded survey: missing boxes, hidden
views and badly aimed frames all show at a glance.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from orbit.space import ExplorationSpace

BOX_COLOUR = (0, 255, 0)


def montage(space: ExplorationSpace, columns: int = 6, tile: int = 192) -> np.ndarray:
    """RGB image of all views in a grid, ground-truth boxes drawn in green."""
    h, w = space.image_size
    scale = tile / max(h, w)
    th, tw = round(h * scale), round(w * scale)
    rows = math.ceil(space.n_views / columns)
    label_h = 18
    sheet = np.full((rows * (th + label_h), columns * tw, 3), 255, dtype=np.uint8)
    for i in range(space.n_views):
        r, c = divmod(i, columns)
        img = cv2.resize(space.views[i], (tw, th), interpolation=cv2.INTER_NEAREST)
        box = space.box(i)
        if box is not None:
            x0, y0, x1, y1 = (round(v * scale) for v in box)
            cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), BOX_COLOUR, 2)
        y, x = r * (th + label_h), c * tw
        sheet[y : y + th, x : x + tw] = img
        vis = space.visible_fraction[i]
        text = f"{i:02d} {space.azimuths_deg[i]:5.1f}d"
        text += "" if np.isnan(vis) else f" vis {vis:.2f}"
        text += "" if box is not None else " no box"
        cv2.putText(
            sheet,
            text,
            (x + 3, y + th + 13),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    return sheet


def write_montage(space: ExplorationSpace, path: Path) -> Path:
    path = Path(path)
    if not cv2.imwrite(str(path), cv2.cvtColor(montage(space), cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return path
