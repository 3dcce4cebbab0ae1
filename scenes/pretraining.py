"""Builds the base detector's training set from procedural scenes and real photographs, and
runs pretraining.

It lives in ``scenes`` because it joins the world generator and the trainee, which knows nothing
of ours. The photographs come from folders the caller names (COCO128 and the raccoon set in
``shared/data``); nothing at run time needs them, only this reproduction of the shipped
weights. Pretraining scenes use seeds from their own range (``scenes.seeds.SEED_OFFSET``) so
that they never coincide with the scenes the agent is trained or evaluated on.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from scenes.scene import RenderedOrbit, render_orbit
from scenes.seeds import SEED_OFFSET
from scenes.world import OBSTACLES, SUBJECTS, SceneConfig
from trainee.backbone import Backbone
from trainee.centernet import Head
from trainee.photos import Photo, photo_views, read_csv_boxes, read_yolo
from trainee.pretrain import PretrainConfig, PretrainData, augmented_copy, pretrain
from trainee.size_prior import SizePrior, SizePriorConfig, centre_samples, fit_size_prior
from trainee.weights import BUILTIN, TRUNK, load_centernet, load_trunk, save_centernet

log = logging.getLogger(__name__)

KINDS = (*SUBJECTS, *OBSTACLES)
MAX_OBJECTS = 1000
"""Instance ids are ``scene * MAX_OBJECTS + object index``: unique while a scene has fewer."""


@dataclass(frozen=True)
class PretrainDataConfig:
    """Which procedural views the base detector learns from."""

    scenes: int = 150
    """Scenes rendered (30 views each)."""
    n_obs: tuple[int, int] = (5, 20)
    """Obstacle count range of the scenes."""
    max_decoys: int = 2
    """Each scene has 0..max_decoys decoys."""
    min_box_px: float = 3.0
    """Objects smaller than this on screen are not labelled."""
    image_size: int = 128
    """View size in pixels (must match the trainee's)."""
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    """The optimisation itself."""
    prior_scenes: int = 150
    """Scenes, after the pretraining scenes in the same seed range, whose object centres the
    size prior is fitted on (0: no prior), beside the photo centres. With the render-only
    backbone, 300 scenes gave the subjects' boxes at their centre cells a mean IoU of 0.793
    with the truth on 40 held-out scenes and 600 scenes 0.801; the shipped real-image model
    uses 150 (about 45,000 centres, with 18,000 from photos) to keep pretraining near 10
    minutes on two cores."""
    size_prior: SizePriorConfig = field(default_factory=SizePriorConfig)
    """The size prior's fit."""
    trunk: str = str(TRUNK)
    """Real-image ``shufflenet_v2_x0_5`` weights the backbone's trunk starts from (and keeps):
    the packaged copy of FastestDet's COCO-trained backbone (``trainee/weights/README.md``)."""
    coco: str | None = None
    """A COCO128-style folder (``images/train2017`` and ``object_detection/labels/train2017``,
    YOLO labels; every object a positive), or None."""
    raccoon: str | None = None
    """The raccoon set's folder (``data/train_labels.csv`` and ``images/``), or None."""
    photo_crops: int = 3
    """Random square crops per photo, beside its letterboxed whole (``trainee.photos``)."""
    prior_photo_copies: int = 8
    """Augmented copies of each photo view whose object centres the size prior is fitted on,
    beside the render scenes: the renders' subjects are 10-60 px, the photos' up to the
    whole view."""


def _render(config: PretrainDataConfig, i: int) -> RenderedOrbit:
    """Pretraining scene ``i`` of the config's seed range, with its decoys by index."""
    seed = SEED_OFFSET + config.pretrain.seed * 100_000 + i
    decoys = i % (config.max_decoys + 1)
    return render_orbit(
        SceneConfig(n_obs=config.n_obs, decoys=decoys, image_size=config.image_size), seed
    )


def _labelled(config: PretrainDataConfig, boxes: np.ndarray) -> np.ndarray:
    """Which of a view's (k, 4) object boxes are labelled: visible and at least min_box_px."""
    ok = ~np.isnan(boxes[:, 0])
    ok[ok] = (
        np.minimum(boxes[ok, 2] - boxes[ok, 0], boxes[ok, 3] - boxes[ok, 1]) >= config.min_box_px
    )
    return ok


def read_photos(config: PretrainDataConfig) -> list[Photo]:
    """The training photographs of the folders the config names (none: an empty list)."""
    photos: list[Photo] = []
    if config.coco:
        root = Path(config.coco)
        photos += read_yolo(
            root / "images" / "train2017", root / "object_detection" / "labels" / "train2017"
        )
    if config.raccoon:
        root = Path(config.raccoon)
        photos += read_csv_boxes(root / "data" / "train_labels.csv", root / "images")
    return photos


def build_photo_views(config: PretrainDataConfig) -> tuple[np.ndarray | None, list[np.ndarray]]:
    """The photos as square views with their boxes (None when the config names no folder)."""
    photos = read_photos(config)
    if not photos:
        return None, []
    rng = np.random.default_rng((config.pretrain.seed, 7))
    return photo_views(photos, config.image_size, config.photo_crops, rng, config.min_box_px)


def build_data(config: PretrainDataConfig) -> PretrainData:
    """Render the pretraining scenes, every visible object of every view a labelled box, and
    add the photo views (read first: a bad folder is named before minutes of rendering)."""
    photos, photo_boxes = build_photo_views(config)
    images, boxes, kinds, colours, instances, scenes = [], [], [], [], [], []
    for i in tqdm(range(config.scenes), desc="render", unit="scene", mininterval=2.0):
        orbit = _render(config, i)
        kind_ids = np.array([KINDS.index(o.kind) for o in orbit.scene.objects])
        rgb = np.array([o.parts[0].colour for o in orbit.scene.objects])
        for v in range(orbit.space.n_views):
            b = orbit.object_boxes[v]
            ok = _labelled(config, b)
            images.append(orbit.space.views[v])
            boxes.append(b[ok])
            kinds.append(kind_ids[ok])
            colours.append(rgb[ok])
            instances.append(i * MAX_OBJECTS + np.flatnonzero(ok))
            scenes.append(i)
    return PretrainData(
        np.stack(images), boxes, kinds, colours, instances, np.array(scenes), photos, photo_boxes
    )


def base_backbone(config: PretrainDataConfig) -> Backbone:
    """A backbone whose trunk holds the config's real-image weights."""
    backbone = Backbone()
    load_trunk(backbone, Path(config.trunk))
    return backbone


def run_pretraining(config: PretrainDataConfig, out: Path = BUILTIN) -> Path:
    """Render, pretrain and save the base weights to ``out``."""
    backbone = base_backbone(config)  # first: a bad trunk file is named before rendering
    data = build_data(config)
    log.info(
        "pretraining on %d views, %d labelled objects",
        len(data.images),
        sum(len(b) for b in data.boxes),
    )
    backbone, head, summary = pretrain(data, config.pretrain, backbone)
    prior = None
    if config.prior_scenes:
        prior, summary["size_prior"] = run_size_prior(config, backbone, data)
    del data
    meta = {
        **summary,
        "scenes": config.scenes,
        "n_obs": list(config.n_obs),
        "image_size": config.image_size,
        "seed": config.pretrain.seed,
        "view_weight": config.pretrain.view_weight,
        "trunk": Path(config.trunk).name,
        "coco": config.coco is not None,
        "raccoon": config.raccoon is not None,
        "photo_crops": config.photo_crops,
    }
    return save_centernet(backbone, head, out, meta, prior)


def run_size_prior(
    config: PretrainDataConfig, backbone: Backbone, data: PretrainData | None = None
) -> tuple[SizePrior, dict]:
    """Fit the size prior on ``backbone``'s features of the ``prior_scenes`` scenes that follow
    the pretraining scenes, and of augmented copies of the photo views (``data``'s, or read
    anew). Scene by scene, so only the object centres stay in memory."""
    inputs, targets = [], []
    first = config.scenes
    backbone.eval()
    photos, photo_boxes = (
        (data.photos, data.photo_boxes or []) if data is not None else build_photo_views(config)
    )
    if photos is not None:
        rng = np.random.default_rng((config.pretrain.seed, 8))
        images, boxes = list(photos), list(photo_boxes)  # the views, then augmented copies
        for _ in range(config.prior_photo_copies - 1):
            for view, view_boxes in zip(photos, photo_boxes, strict=True):
                image, moved, _ = augmented_copy(view, view_boxes, rng, config.pretrain)
                images.append(image)
                boxes.append(moved)
        for i in tqdm(range(0, len(images), 256), desc="photo centres", unit="batch"):
            x, y = centre_samples(backbone, np.stack(images[i : i + 256]), boxes[i : i + 256])
            inputs.append(x)
            targets.append(y)
    for i in tqdm(range(first, first + config.prior_scenes), desc="render", unit="scene"):
        orbit = _render(config, i)
        boxes = [b[_labelled(config, b)] for b in orbit.object_boxes]
        x, y = centre_samples(backbone, orbit.space.views, boxes)
        inputs.append(x)
        targets.append(y)
    prior, summary = fit_size_prior(torch.cat(inputs), torch.cat(targets), config.size_prior)
    return prior, {**summary, "scenes": [first, first + config.prior_scenes]}


def add_size_prior(config: PretrainDataConfig, path: Path) -> Path:
    """Fit a size prior for the base weights in ``path`` and store it there (the rest of the
    file unchanged): how a weights file made before the prior gets one."""
    backbone, head = Backbone(), Head()
    meta = load_centernet(backbone, head, path)
    prior, meta["size_prior"] = run_size_prior(config, backbone)
    return save_centernet(backbone, head, path, meta, prior)
