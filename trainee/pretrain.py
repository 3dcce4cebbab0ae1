"""Pretraining of the base CenterNet: a generic objectness detector (the episode's P_0 model).

The paper's base SSD is "poor but not useless" on a new subject (P_0 about 0.2): it knows what
objects look like, not which one the operator cares about. We get the same starting point by
training on procedural views where *every* object (subject, obstacles, decoys) is a positive:
the detector fires on all of them, so on a new scene the subject is found but ranked among
obstacles, and online training must learn which one is wanted.

Two auxiliary heads, discarded afterwards, make the frozen features worth training a head on:
the object's kind (14 classes) and its colour. Without them, "objectness" features need not
tell a red car from a blue car, and the online head could never learn to ignore a decoy.

A cross-view consistency loss (``PretrainConfig.view_weight``) makes the same object's features
alike from every side. The operator labels one or two views and AP counts all 30, so the online
head generalises only as far as the subject's features do. On 30 validation episodes it raised
P_100 after a single ask from 0.71 to 0.78; weights of 1 and 2 cost more detection than they
gained.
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
from trainee.backbone import FEATURES, Backbone
from trainee.centernet import (
    STRIDE,
    Head,
    box_loss,
    centre_cell,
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
    view_weight: float = 0.5
    """Weight of the cross-view consistency loss (0: off). Each batch then holds pairs of
    views of the same scene, and the features at an object's centre in one view must pick out
    that same object's centre in the other among every object of the batch (a supervised
    contrastive loss, Khosla et al. 2020). Online training labels one view and is scored on
    all 30: what it learns from the subject's features there transfers only as far as those
    features stay alike around the orbit."""
    temperature: float = 0.1
    """Softmax temperature of the consistency loss."""
    embedding: int = 32
    """Width of the projection the consistency loss compares (discarded afterwards)."""
    photos_per_batch: int = 8
    """Real photo views (``PretrainData.photos``) added to each batch of renders: the
    detection loss sees both, the auxiliary losses only the renders (photos carry no kind,
    colour or second view). Without photos the base model found nothing on a real ring."""

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 2 or self.embedding < 1:
            raise ValueError("need steps >= 1, batch_size >= 2 and embedding >= 1")
        if self.view_weight < 0.0 or not self.temperature > 0.0:
            raise ValueError(
                f"need view_weight >= 0 and temperature > 0, got {self.view_weight}, "
                f"{self.temperature}"
            )
        if self.photos_per_batch < 0:
            raise ValueError(f"photos_per_batch must be >= 0, got {self.photos_per_batch}")
        if self.view_weight > 0.0 and self.batch_size % 2:
            raise ValueError(f"the consistency loss pairs views: batch_size {self.batch_size}")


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
    instances: list[np.ndarray] | None = None
    """Per image (k,) int ids, the same for one object in every view of its scene and unique
    across scenes; needed only by the cross-view consistency loss."""
    scenes: np.ndarray | None = None
    """(M,) int: the scene of each image; needed only by the consistency loss."""
    photos: np.ndarray | None = None
    """(P, H, W, 3) uint8 real photo views (``trainee.photos.photo_views``), or None."""
    photo_boxes: list[np.ndarray] | None = None
    """Per photo view its (k, 4) object boxes, every object a positive."""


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
            ix, iy = centre_cell(box, grid)
            target[b, iy, ix] = val
            mask[b, iy, ix, 0] = 1.0
    return torch.from_numpy(target), torch.from_numpy(mask)


def _view_pairs(rng: np.random.Generator, scenes: np.ndarray, n_pairs: int) -> np.ndarray:
    """Image indices of ``n_pairs`` pairs of distinct views, each pair from one scene."""
    picks = rng.choice(np.unique(scenes), size=n_pairs, replace=False)
    pairs = [rng.choice(np.flatnonzero(scenes == s), size=2, replace=False) for s in picks]
    return np.concatenate(pairs)


def cosine_schedule(
    optimizer: torch.optim.Optimizer, steps: int
) -> torch.optim.lr_scheduler.LambdaLR:
    """The learning rate from its peak down a half cosine to 5% of it over ``steps``: the
    offline fits (pretraining and the size prior) end on small steps, not on zero."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * s / steps))
    )


def consistency_loss(
    embeddings: torch.Tensor, instances: torch.Tensor, temperature: float
) -> torch.Tensor:
    """Supervised contrastive loss: each embedding against all others, same instance positive.

    ``embeddings`` (n, d) are L2-normalised; anchors without a positive contribute nothing,
    and the loss is 0 when no anchor has one.
    """
    n = embeddings.shape[0]
    logits = embeddings @ embeddings.t() / temperature
    self_mask = torch.eye(n, dtype=torch.bool)
    logits = logits.masked_fill(self_mask, float("-inf"))
    positive = (instances[:, None] == instances[None, :]) & ~self_mask
    has = positive.any(dim=1)
    if not bool(has.any()):
        return embeddings.sum() * 0.0
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    per_anchor = (log_prob.masked_fill(~positive, 0.0)).sum(1) / positive.sum(1).clamp(min=1)
    return -per_anchor[has].mean()


def augmented_copy(
    image: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, config: PretrainConfig
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """A randomly warped and jittered copy of ``image``, the boxes that survive it and their
    indices among ``boxes``."""
    size = image.shape[:2]
    matrix = random_affine(rng, config.augment, size)
    out = colour_jitter(apply_affine(image, matrix), rng, config.augment)
    moved = [transform_box(b, matrix, size, config.augment.min_box_fraction) for b in boxes]
    keep = [j for j, b in enumerate(moved) if b is not None]
    return out, np.array([moved[j] for j in keep]).reshape(-1, 4), keep


def pretrain(
    data: PretrainData, config: PretrainConfig, backbone: Backbone | None = None
) -> tuple[Backbone, Head, dict]:
    """Train the backbone's neck and the head on ``data``; returns them and a summary.

    ``backbone`` brings the real-image trunk (``trainee.weights.load_trunk``); it stays frozen,
    so the trunk keeps what it learnt from real photos (None: a random trunk, for tests).
    """
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    backbone, head = backbone or Backbone(), Head()
    backbone.trunk.requires_grad_(False)
    n_photos = len(data.photos) if data.photos is not None else 0
    per_batch = config.photos_per_batch if n_photos else 0
    kind_head = nn.Linear(FEATURES, config.n_kinds)
    colour_head = nn.Linear(FEATURES, 3)
    projection = nn.Linear(FEATURES, config.embedding)
    modules = nn.ModuleList([backbone, head, kind_head, colour_head, projection])
    views = config.view_weight > 0.0
    if views and (data.instances is None or data.scenes is None):
        raise ValueError("view_weight > 0 needs the data's instances and scenes")
    if views and len(np.unique(data.scenes)) < config.batch_size // 2:
        raise ValueError(f"the consistency loss needs {config.batch_size // 2} scenes per batch")
    trained = [p for p in modules.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(trained, lr=config.lr)
    schedule = cosine_schedule(optimizer, config.steps)
    m, size = len(data.images), data.images.shape[1:3]
    grid = (size[0] // STRIDE, size[1] // STRIDE)
    history = []
    modules.train()
    for _step in tqdm(range(config.steps), desc="pretrain", unit="step", mininterval=2.0):
        if views:
            assert data.scenes is not None
            idx = _view_pairs(rng, data.scenes, config.batch_size // 2)
        else:
            idx = rng.integers(m, size=config.batch_size)
        images, boxes, kinds, colours, instances = [], [], [], [], []
        for i in idx:
            image, moved, keep = augmented_copy(data.images[i], data.boxes[i], rng, config)
            images.append(image)
            boxes.append(moved)
            kinds.append(data.kinds[i][keep])
            colours.append(data.colours[i][keep].reshape(-1, 3))
            if views:
                assert data.instances is not None
                instances.append(data.instances[i][keep])
        renders = len(images)
        for i in rng.integers(n_photos, size=per_batch):
            assert data.photos is not None and data.photo_boxes is not None
            image, moved, _ = augmented_copy(data.photos[i], data.photo_boxes[i], rng, config)
            images.append(image)
            boxes.append(moved)
        heat_t, reg_t, mask_t = make_targets(boxes, grid)
        all_feats = channels_last(backbone(to_tensor(np.stack(images))))
        heat, reg = head(all_feats)
        det = focal_loss(heat, heat_t) + box_loss(reg, reg_t, mask_t)
        feats, boxes = all_feats[:renders], boxes[:renders]  # the auxiliary losses: renders only
        kind_t, kind_m = _centre_targets(boxes, kinds, grid, 1)
        colour_t, _ = _centre_targets(boxes, colours, grid, 3)
        at_centre = kind_m[..., 0] > 0
        kind_loss = nn.functional.cross_entropy(
            kind_head(feats[at_centre]), kind_t[..., 0][at_centre].long(), reduction="sum"
        ) / kind_m.sum().clamp(min=1.0)
        colour_loss = box_loss(torch.sigmoid(colour_head(feats)), colour_t, kind_m) * 3
        loss = det + config.aux_weight * (kind_loss + colour_loss)
        view_loss = torch.zeros(())
        if views:
            inst_t, _ = _centre_targets(boxes, instances, grid, 1)
            embedded = nn.functional.normalize(projection(feats[at_centre]), dim=1)
            view_loss = consistency_loss(
                embedded, inst_t[..., 0][at_centre].long(), config.temperature
            )
            loss = loss + config.view_weight * view_loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        history.append(
            (
                float(det.detach()),
                float(kind_loss.detach()),
                float(colour_loss.detach()),
                float(view_loss.detach()),
            )
        )
    modules.eval()
    tail = np.asarray(history[-100:]).mean(axis=0)
    summary = {
        "steps": config.steps,
        "batch_size": config.batch_size,
        "images": m,
        "photos": n_photos,
        "photos_per_batch": per_batch,
        "final_detection_loss": round(float(tail[0]), 4),
        "final_kind_loss": round(float(tail[1]), 4),
        "final_colour_loss": round(float(tail[2]), 4),
        "final_view_loss": round(float(tail[3]), 4),
    }
    log.info("pretraining done: %s", summary)
    return backbone, head, summary
