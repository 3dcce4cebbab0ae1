"""A small CenterNet: the network behind the fast trainee, its targets, losses and decoding.

Why CenterNet: a detector whose output is a per-cell heatmap plus per-cell box size is linear
in its last layers, so it can be split into a frozen backbone (``trainee/backbone.py``), whose
stride-8 features of an episode's views are computed once, and a light head that is all that
online training touches. The same network also runs whole, end to end, as the naive
reference the fast path is measured against.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (torch's convention)
from torch import nn

from trainee.backbone import FEATURES, STRIDE

HEAD_HIDDEN = 16
"""Hidden width of each output branch of the head; online cost is linear in it."""
PRIOR = 0.1
"""Initial heatmap probability, as in CenterNet's bias initialisation."""


class Head(nn.Module):
    """Channels-last features (..., h, w, C) -> heatmap logits (..., h, w, 1), boxes (..., 4).

    Box regression per cell: log width and log height in cells, and the centre's offset within
    the cell. The head works per cell, so it is written with ``Linear`` layers on channels-last
    features: the same maths as 1x1 convolutions, at a fraction of their overhead on the tiny
    batches of online training. Both outputs share one hidden layer, computed in one matmul.
    """

    def __init__(self) -> None:
        super().__init__()
        self.hidden = nn.Linear(FEATURES, 2 * HEAD_HIDDEN)
        self.heatmap = nn.Linear(HEAD_HIDDEN, 1)
        self.box = nn.Linear(HEAD_HIDDEN, 4)
        nn.init.constant_(self.heatmap.bias, -math.log((1 - PRIOR) / PRIOR))

    def forward(self, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.relu(self.hidden(f))
        return self.heatmap(h[..., :HEAD_HIDDEN]), self.box(h[..., HEAD_HIDDEN:])

    def branch(self, box: bool) -> list[torch.Tensor]:
        """The parameters of one output branch, as detached views that write through to the
        weights: its half of the shared hidden layer (the split :meth:`forward` makes) and its
        output layer. ``box`` picks the box-size branch, otherwise the heatmap's."""
        rows = slice(HEAD_HIDDEN, None) if box else slice(None, HEAD_HIDDEN)
        out = self.box if box else self.heatmap
        hidden = self.hidden
        return [
            hidden.weight.detach()[rows],
            hidden.bias.detach()[rows],
            out.weight.detach(),
            out.bias.detach(),
        ]


def channels_last(features: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) backbone output -> (B, h, w, C), the layout the head and caches use."""
    return features.permute(0, 2, 3, 1).contiguous()


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float32 in [0, 1]."""
    arr = np.ascontiguousarray(images)
    if not arr.flags.writeable:  # torch refuses to wrap read-only memory (exploration spaces)
        arr = arr.copy()
    return torch.from_numpy(arr).permute(0, 3, 1, 2).float().div_(255.0)


def centre_cell(box: np.ndarray, grid: tuple[int, int]) -> tuple[int, int]:
    """(column, row) of the feature cell holding the centre of ``box`` (x0, y0, x1, y1 in input
    pixels) on a (h, w) grid: where :func:`make_targets` puts the object's peak, and so where
    anything else tied to an object (auxiliary targets, its features) must be read."""
    h, w = grid
    ix = min(int((box[0] + box[2]) / 2 / STRIDE), w - 1)
    iy = min(int((box[1] + box[3]) / 2 / STRIDE), h - 1)
    return ix, iy


def make_targets(
    boxes: list[np.ndarray], grid: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Heatmap (B, h, w, 1), box targets (B, h, w, 4) and box mask (B, h, w, 1) for a batch.

    ``boxes[b]`` is a (k, 4) array of the objects in image ``b`` (k = 0: a pure negative). Each
    object is a Gaussian bump on the heatmap, peaking at 1 at its centre cell, with a spread
    proportional to its size, as in CenterNet.
    """
    h, w = grid
    heat = np.zeros((len(boxes), h, w, 1), dtype=np.float32)
    reg = np.zeros((len(boxes), h, w, 4), dtype=np.float32)
    mask = np.zeros((len(boxes), h, w, 1), dtype=np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    for b, objs in enumerate(boxes):
        for x0, y0, x1, y1 in np.asarray(objs, dtype=np.float64).reshape(-1, 4):
            cx, cy = (x0 + x1) / 2 / STRIDE, (y0 + y1) / 2 / STRIDE
            bw, bh = max(x1 - x0, 1.0) / STRIDE, max(y1 - y0, 1.0) / STRIDE
            ix, iy = centre_cell((x0, y0, x1, y1), grid)
            sx, sy = max(bw / 6, 0.4), max(bh / 6, 0.4)
            bump = np.exp(-((xs - ix) ** 2) / (2 * sx * sx) - ((ys - iy) ** 2) / (2 * sy * sy))
            np.maximum(heat[b, :, :, 0], bump, out=heat[b, :, :, 0])
            heat[b, iy, ix, 0] = 1.0
            reg[b, iy, ix] = (math.log(bw), math.log(bh), cx - ix, cy - iy)
            mask[b, iy, ix, 0] = 1.0
    return torch.from_numpy(heat), torch.from_numpy(reg), torch.from_numpy(mask)


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of objects (at least 1)."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1.0).float()
    pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
    neg_loss = -(torch.log(1 - p) * p**2 * (1 - target) ** 4 * (1 - pos)).sum()
    return (pos_loss + neg_loss) / pos.sum().clamp(min=1.0)


def box_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L1 on log size and offset at object centres."""
    return (F.l1_loss(pred, target, reduction="none") * mask).sum() / mask.sum().clamp(min=1.0)


def decode(
    heat_logits: torch.Tensor, box: torch.Tensor, top_k: int, threshold: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Peaks of the heatmap as (boxes (k, 4) in input pixels, scores (k,)), per image.

    ``heat_logits`` (B, h, w, 1) and ``box`` (B, h, w, 4) are the head's outputs.

    A peak is a cell that is the maximum of its 3x3 neighbourhood: CenterNet's replacement for
    non-maximum suppression, and vectorised across the whole batch.
    """
    heat = torch.sigmoid(heat_logits[..., 0])[:, None]  # (B, 1, h, w) for the pooling
    peaks = heat * (heat == F.max_pool2d(heat, 3, stride=1, padding=1)).float()
    b, _, h, w = heat.shape
    k = min(top_k, h * w)
    scores, idx = peaks.view(b, -1).topk(k, dim=1)
    iy, ix = (idx // w).float(), (idx % w).float()
    reg = box.reshape(b, h * w, 4).gather(1, idx[:, :, None].expand(b, k, 4)).permute(0, 2, 1)
    bw, bh = reg[:, 0].clamp(-3, 5).exp(), reg[:, 1].clamp(-3, 5).exp()
    cx, cy = ix + reg[:, 2], iy + reg[:, 3]
    boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], dim=2) * STRIDE
    boxes[..., 0::2] = boxes[..., 0::2].clamp(0, w * STRIDE)
    boxes[..., 1::2] = boxes[..., 1::2].clamp(0, h * STRIDE)
    scores_np, boxes_np = scores.numpy().astype(np.float64), boxes.numpy().astype(np.float64)
    out = []
    for i in range(b):
        keep = scores_np[i] >= threshold
        out.append((boxes_np[i][keep], scores_np[i][keep]))
    return out
