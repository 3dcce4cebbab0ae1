"""Builds the base detector's training set from procedural scenes and runs pretraining.

It lives in ``scenes`` because it joins the world generator and the trainee, which knows nothing
of ours. Pretraining scenes use seeds from their own range (``scenes.seeds.SEED_OFFSET``) so that
they never coincide with the scenes the agent is trained or evaluated on.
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
from trainee.centernet import Backbone, Head
from trainee.pretrain import PretrainConfig, PretrainData, pretrain
from trainee.size_prior import SizePrior, SizePriorConfig, centre_samples, fit_size_prior
from trainee.weights import BUILTIN, load_centernet, save_centernet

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
    prior_scenes: int = 600
    """Scenes, after the pretraining scenes in the same seed range, whose object centres the
    size prior is fitted on (0: no prior). 600 scenes are about 180,000 centres. On 40
    held-out scenes the subjects' boxes it draws at their centre cells had a mean IoU with
    the truth of 0.793 when fitted on 300 scenes and 0.801 on 600."""
    size_prior: SizePriorConfig = field(default_factory=SizePriorConfig)
    """The size prior's fit."""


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


def build_data(config: PretrainDataConfig) -> PretrainData:
    """Render the pretraining scenes; every visible object of every view is a labelled box."""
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
    return PretrainData(np.stack(images), boxes, kinds, colours, instances, np.array(scenes))


def run_pretraining(config: PretrainDataConfig, out: Path = BUILTIN) -> Path:
    """Render, pretrain and save the base weights to ``out``."""
    data = build_data(config)
    log.info(
        "pretraining on %d views, %d labelled objects",
        len(data.images),
        sum(len(b) for b in data.boxes),
    )
    backbone, head, summary = pretrain(data, config.pretrain)
    del data
    prior = None
    if config.prior_scenes:
        prior, summary["size_prior"] = run_size_prior(config, backbone)
    meta = {
        **summary,
        "scenes": config.scenes,
        "n_obs": list(config.n_obs),
        "image_size": config.image_size,
        "seed": config.pretrain.seed,
        "view_weight": config.pretrain.view_weight,
    }
    return save_centernet(backbone, head, out, meta, prior)


def run_size_prior(config: PretrainDataConfig, backbone: Backbone) -> tuple[SizePrior, dict]:
    """Fit the size prior on ``backbone``'s features of the ``prior_scenes`` scenes that follow
    the pretraining scenes. Scene by scene, so only the object centres stay in memory."""
    inputs, targets = [], []
    first = config.scenes
    backbone.eval()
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
