"""From a seed to an exploration space: draw a scene, render its 30 orbit views, box the subject.

The subject's ground-truth box is the bounding box of its visible pixels in the segmentation
mask. Its visible fraction is those pixels over the pixels it covers when rendered alone; below
``SceneConfig.hidden_threshold`` the view has no ground-truth box, as an operator would answer
"not visible". The boxes of every other object are kept too: pretraining the trainee's generic
objectness detector needs them.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass

import numpy as np

from orbit.geometry import OrbitConfig
from orbit.space import ExplorationSpace
from scenes.render import Renderer, shoot, subject_box
from scenes.world import Scene, SceneConfig, generate_scene

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RenderedOrbit:
    """Everything the simulator knows about one orbit: the space plus all objects' boxes."""

    space: ExplorationSpace
    scene: Scene
    object_boxes: np.ndarray
    """(n_views, n_objects, 4) visible box of every object per view (index 0 is the subject)."""


@functools.cache
def _renderers() -> tuple[Renderer, Renderer]:
    """One full-scene and one subject-only renderer per process, reused across scenes."""
    return Renderer(), Renderer()


def scene_orbit(scene: Scene, config: SceneConfig) -> OrbitConfig:
    """The orbit the views are taken from: the configured one, or with a varied look the
    elevation, standoff and field of view it drew."""
    if scene.look is None:
        return config.orbit
    look = scene.look
    return dataclasses.replace(
        config.orbit,
        elevation_deg=look.elevation_deg,
        distance_m=look.distance_m,
        fov_deg=look.fov_deg,
    )


def camera_pose(scene: Scene, config: SceneConfig, view: int) -> tuple[np.ndarray, np.ndarray]:
    """Eye and target of view ``view``: the orbit is centred on the (perturbed) aim point."""
    centre = np.asarray(scene.centre, dtype=np.float64)
    return scene_orbit(scene, config).camera_position(view, centre), centre


def on_orbit(scene: Scene, orbit: OrbitConfig) -> Scene:
    """The scene as a camera flown on ``orbit`` sees it (a live vehicle's, whose pose and lens
    are its own): a varied look keeps its textures, light, haze and sensor, and takes the
    orbit's elevation, standoff and field of view instead of the ones it drew."""
    if scene.look is None:
        return scene
    look = dataclasses.replace(
        scene.look,
        elevation_deg=orbit.elevation_deg,
        distance_m=orbit.distance_m,
        fov_deg=orbit.fov_deg,
    )
    return dataclasses.replace(scene, look=look)


def render_orbit(config: SceneConfig, seed: int, scene: Scene | None = None) -> RenderedOrbit:
    """Render all views of the scene drawn from ``seed`` (or of ``scene``, drawn from it)."""
    scene = generate_scene(config, seed) if scene is None else scene
    full, alone = _renderers()
    full.load(scene)
    alone.load(scene, subject_only=True)
    orbit = scene_orbit(scene, config)
    n, size = orbit.n_views, config.image_size
    views = np.empty((n, size, size, 3), dtype=np.uint8)
    object_boxes = np.empty((n, len(scene.objects), 4))
    fractions = np.empty(n)
    subject_boxes = np.full((n, 4), np.nan)
    for v in range(n):
        eye, target = camera_pose(scene, config, v)
        views[v], object_boxes[v], fractions[v] = shoot(
            full, alone, eye, target, orbit.fov_deg, size, len(scene.objects), frame=v
        )
        box = subject_box(object_boxes[v], fractions[v], config.hidden_threshold, config.min_box_px)
        if box is not None:
            subject_boxes[v] = box
    space = ExplorationSpace(
        views=views,
        boxes=subject_boxes,
        azimuths_deg=orbit.azimuths_deg(),
        visible_fraction=np.clip(fractions, 0.0, 1.0),
        metadata={
            **scene.metadata(),
            "image_size": size,
            "orbit": {
                "n_views": n,
                "elevation_deg": orbit.elevation_deg,
                "distance_m": orbit.distance_m,
                "fov_deg": orbit.fov_deg,
            },
        },
    )
    return RenderedOrbit(space, scene, object_boxes)


def render_space(config: SceneConfig, seed: int, scene: Scene | None = None) -> ExplorationSpace:
    """The exploration space of the scene drawn from ``seed`` (or of ``scene``)."""
    return render_orbit(config, seed, scene).space
