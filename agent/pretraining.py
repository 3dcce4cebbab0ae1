"""Builds the base detector's training set from procedural scenes and runs pretraining.

It lives in ``agent`` because it joins the simulator (``sitl``) and the trainee, which must not
know about each other. Pretraining scenes use seeds from their own range (``SEED_OFFSET``) so that
they never coincide with the scenes the agent is evaluated on.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sitl.scene import render_orbit
from sitl.world import OBSTACLES, SUBJECTS, SceneConfig
from trainee.pretrain import PretrainConfig, PretrainData, pretrain
from trainee.weights import BUILTIN, save_centernet

log = logging.getLogger(__name__)

SEED_OFFSET = 10_000_000
"""Pretraining scene ``i`` is drawn from seed ``SEED_OFFSET + i``."""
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


def build_data(config: PretrainDataConfig) -> PretrainData:
    """Render the pretraining scenes; every visible object of every view is a labelled box."""
    images, boxes, kinds, colours, instances, scenes = [], [], [], [], [], []
    for i in tqdm(range(config.scenes), desc="render", unit="scene", mininterval=2.0):
        seed = SEED_OFFSET + config.pretrain.seed * 100_000 + i
        decoys = i % (config.max_decoys + 1)
        orbit = render_orbit(
            SceneConfig(n_obs=config.n_obs, decoys=decoys, image_size=config.image_size), seed
        )
        kind_ids = np.array([KINDS.index(o.kind) for o in orbit.scene.objects])
        rgb = np.array([o.parts[0].colour for o in orbit.scene.objects])
        for v in range(orbit.space.n_views):
            b = orbit.object_boxes[v]
            ok = ~np.isnan(b[:, 0])
            ok[ok] = np.minimum(b[ok, 2] - b[ok, 0], b[ok, 3] - b[ok, 1]) >= config.min_box_px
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
    meta = {
        **summary,
        "scenes": config.scenes,
        "n_obs": list(config.n_obs),
        "image_size": config.image_size,
        "seed": config.pretrain.seed,
        "view_weight": config.pretrain.view_weight,
    }
    return save_centernet(backbone, head, out, meta)
