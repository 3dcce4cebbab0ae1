"""Pretraining of the base CenterNet: a generic objectness detector (the episode's P_0 model).

The paper's base SSD is "poor but not useless" on a new subject (P_0 about 0.2): it knows what
objects look like, not which one the operator cares about. We get the same starting point by
training on procedural views where *every* object (subject, obstacles, decoys) is a positive:
the detector fires on all of them, so on a new scene the subject is found but ranked among
obstacles, and online training must learn which one is wanted.

Two auxiliary heads, discarded afterwards, make the frozen features worth training a head on:
the object's kind (14 classes) and its colour. Without them, "objectness" features need not
tell a red car from a blue car, and the online head could never learn to ignore a decoy.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from trainee.augment import AugmentConfig, apply_affine, colour_jitter, random_affine, transform_box
from trainee.centernet import (
    FEATURES,
    STRIDE,
    Backbone,
    Head,
    box_loss,
    channels_last,
    focal_loss,
    make_targets,
    to_tensor,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PretrainConfig:
    """Offline pretraining of the base detector."""

    steps: int = 3000
    """Gradient steps."""
    batch_size: int = 16
    """Images per step."""
    lr: float = 3e-3
    """Peak Adam learning rate (cosine decay to 5% of it)."""
    n_kinds: int = 14
    """Object kinds for the auxiliary classification head (6 subjects + 8 obstacles)."""
    aux_weight: float = 0.5
    """Weight of the kind and colour losses beside detection."""
    seed: int = 0
    """Seeds sampling, augmentation and initialisation."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Augmentation of pretraining images."""


@dataclass(frozen=True)
class PretrainData:
    """Views and, per view, every object's box, kind and colour."""

    images: np.ndarray
    """(M, H, W, 3) uint8."""
    boxes: list[np.ndarray]
    """Per image (k, 4) boxes."""
    kinds: list[np.ndarray]
    """Per image (k,) int kind indices."""
    colours: list[np.ndarray]
    """Per image (k, 3) RGB in [0, 1]."""


def _centre_targets(
    boxes: list[np.ndarray], values: list[np.ndarray], grid: tuple[int, int], width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-cell targets placed at object centres, with a mask of where they are defined."""
    h, w = grid
    target = np.zeros((len(boxes), h, w, width), dtype=np.float32)
    mask = np.zeros((len(boxes), h, w, 1), dtype=np.float32)
    for b, (objs, vals) in enumerate(zip(boxes, values, strict=True)):
        for box, val in zip(
            objs.reshape(-1, 4), np.asarray(vals).reshape(len(objs), -1), strict=True
        ):
            ix = min(int((box[0] + box[2]) / 2 / STRIDE), w - 1)
            iy = min(int((box[1] + box[3]) / 2 / STRIDE), h - 1)
            target[b, iy, ix] = val
            mask[b, iy, ix, 0] = 1.0
    return torch.from_numpy(target), torch.from_numpy(mask)


def pretrain(data: PretrainData, config: PretrainConfig) -> tuple[Backbone, Head, dict]:
    """Train the backbone and head on ``data``; returns them and a summary of the run."""
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    backbone, head = Backbone(), Head()
    kind_head = nn.Linear(FEATURES, config.n_kinds)
    colour_head = nn.Linear(FEATURES, 3)
    modules = nn.ModuleList([backbone, head, kind_head, colour_head])
    optimizer = torch.optim.Adam(modules.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * s / config.steps))
    )
    m, size = len(data.images), data.images.shape[1:3]
    grid = (size[0] // STRIDE, size[1] // STRIDE)
    history = []
    modules.train()
    for _step in tqdm(range(config.steps), desc="pretrain", unit="step", mininterval=2.0):
        idx = rng.integers(m, size=config.batch_size)
        images, boxes, kinds, colours = [], [], [], []
        for i in idx:
            matrix = random_affine(rng, config.augment, size)
            images.append(colour_jitter(apply_affine(data.images[i], matrix), rng, config.augment))
            moved = [
                transform_box(b, matrix, size, config.augment.min_box_fraction)
                for b in data.boxes[i]
            ]
            keep = [j for j, b in enumerate(moved) if b is not None]
            boxes.append(np.array([moved[j] for j in keep]).reshape(-1, 4))
            kinds.append(data.kinds[i][keep])
            colours.append(data.colours[i][keep].reshape(-1, 3))
        heat_t, reg_t, mask_t = make_targets(boxes, grid)
        kind_t, kind_m = _centre_targets(boxes, kinds, grid, 1)
        colour_t, _ = _centre_targets(boxes, colours, grid, 3)
        feats = channels_last(backbone(to_tensor(np.stack(images))))
        heat, reg = head(feats)
        det = focal_loss(heat, heat_t) + box_loss(reg, reg_t, mask_t)
        at_centre = kind_m[..., 0] > 0
        kind_loss = nn.functional.cross_entropy(
            kind_head(feats[at_centre]), kind_t[..., 0][at_centre].long(), reduction="sum"
        ) / kind_m.sum().clamp(min=1.0)
        colour_loss = box_loss(torch.sigmoid(colour_head(feats)), colour_t, kind_m) * 3
        loss = det + config.aux_weight * (kind_loss + colour_loss)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        history.append(
            (float(det.detach()), float(kind_loss.detach()), float(colour_loss.detach()))
        )
    modules.eval()
    tail = np.asarray(history[-100:]).mean(axis=0)
    summary = {
        "steps": config.steps,
        "batch_size": config.batch_size,
        "images": m,
        "final_detection_loss": round(float(tail[0]), 4),
        "final_kind_loss": round(float(tail[1]), 4),
        "final_colour_loss": round(float(tail[2]), 4),
    }
    log.info("pretraining done: %s", summary)
    return backbone, head, summary
