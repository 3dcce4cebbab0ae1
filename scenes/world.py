"""Procedural orbit scenes, as the paper generates them, described as plain data.

A scene is one subject (house, plane, cube, capsule, car or sphere, or on request one of
pybullet's textured models) at the origin, ``n_obs`` obstacles of eight types placed in an
annulus around it, optional decoys (objects of the subject's kind in other colours), optional
props (pybullet's textured models, ``scenes/meshes.py``), a ground colour and an orbit centre
perturbed from the subject by up to 5 m, as a GPS error would. Every random value is drawn
here, from the seed's streams, before anything is built, so that the full render and the
subject-only render (for the visible fraction) see exactly the same scene, and the same seed
always gives the same scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orbit.geometry import OrbitConfig
from scenes.meshes import MESH_KINDS, MESHES, draw_size, footprint_m, mesh_offset, mesh_scale
from scenes.style import STYLES, Look, draw_look, photo_files

SUBJECTS = ("house", "plane", "cube", "capsule", "car", "sphere")
SUBJECT_KINDS = (*SUBJECTS, *MESH_KINDS)
"""Every kind a scene may be asked for; a scene draws its subject from SUBJECTS only."""
OBSTACLES = ("building", "tower", "wall", "silo", "pole", "tree", "rock", "billboard")
PROP_SIZE_M = (1.5, 8.0)
"""Range of a prop's largest side, drawn log-uniform."""
NATURAL = (1.0, 1.0, 1.0)
"""A mesh's colour that keeps its own colours and texture (any other tints it)."""

Shape = str  # "box" | "sphere" | "cylinder" | "capsule" | "mesh"


@dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object's frame (x forward, z up, metres)."""

    shape: Shape
    size: tuple[float, ...]
    """box: half extents (x, y, z); sphere: (radius,); cylinder/capsule: (radius, length);
    mesh: (scale,)."""
    offset: tuple[float, float, float]
    colour: tuple[float, float, float]
    """RGB in [0, 1]."""
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Roll, pitch, yaw of the part in the object's frame, radians (cylinders lie along z)."""
    mesh: str = ""
    """For shape "mesh": the model's kind in ``scenes.meshes.MESHES`` (a mesh object is that
    one part)."""


@dataclass(frozen=True)
class SceneObject:
    """A placed object: a kind, its role in the scene and its parts."""

    kind: str
    role: str
    """"subject", "decoy", "obstacle" or "prop"."""
    x: float
    y: float
    yaw: float
    parts: tuple[Part, ...]
    radius: float
    """Footprint radius (m) used to keep objects apart."""


@dataclass(frozen=True)
class SceneConfig:
    """What scenes look like; the defaults are the paper's evaluation distribution."""

    orbit: OrbitConfig = field(default_factory=OrbitConfig)
    """Geometry of the orbit the views are taken from."""
    subject: str | None = None
    """One of SUBJECT_KINDS (the paper's six, or a pybullet model), or None to draw one of
    SUBJECTS uniformly per scene."""
    n_obs: tuple[int, int] = (10, 15)
    """Inclusive range of the number of obstacles (paper: 10-15 to evaluate, 10->20 to train)."""
    decoys: int = 0
    """Objects of the subject's kind in other colours (false-positive bait, as in the field)."""
    props: tuple[int, int] = (0, 0)
    """Inclusive range of the number of props: pybullet's textured models (``scenes/meshes.py``:
    duck, teddy, r2d2, racecar, husky, soccer ball, table, a1) placed among the obstacles,
    1.5-8 m across. Drawn from their own stream: (0, 0) leaves every scene as it was."""
    annulus_m: tuple[float, float] = (10.0, 35.0)
    """Inner and outer radius of the region obstacles and decoys are placed in."""
    centre_jitter_m: float = 5.0
    """Maximum horizontal offset of the orbit centre from the subject (aiming error)."""
    image_size: int = 128
    """Side of the square views given to the trainee, in pixels."""
    hidden_threshold: float = 0.25
    """Visible fraction below which a view has no ground-truth box (subject hidden)."""
    min_box_px: float = 3.0
    """A visible subject smaller than this (either side, pixels) has no ground-truth box."""
    style: str = "flat"
    """How scenes are photographed (``scenes/style.py``): "flat" (the paper's flat colours,
    white light, the orbit's own camera; every table before issue 24), "varied" (textures,
    light, sky, haze, camera elevation, standoff and field of view, blur, noise and JPEG drawn
    per scene) or "mixed" (each scene flat or varied, even odds, drawn from its seed: a policy
    trained on it keeps seeing the world it was first trained on)."""
    texture_dir: str | None = None
    """With the varied (or mixed) style, a directory of photographs to cut textures from (for
    example ``../shared/data/coco128``); None: procedural textures only."""

    def __post_init__(self) -> None:
        if self.subject is not None and self.subject not in SUBJECT_KINDS:
            raise ValueError(
                f"subject must be one of {SUBJECT_KINDS} or None, got {self.subject!r}"
            )
        lo, hi = self.n_obs
        if not 0 <= lo <= hi <= 60:
            raise ValueError(f"n_obs must be a range 0 <= lo <= hi <= 60, got {self.n_obs}")
        if self.decoys < 0 or self.decoys > 10:
            raise ValueError(f"decoys must be in [0, 10], got {self.decoys}")
        lo, hi = self.props
        if not 0 <= lo <= hi <= 20:
            raise ValueError(f"props must be a range 0 <= lo <= hi <= 20, got {self.props}")
        inner, outer = self.annulus_m
        if not 0.0 < inner < outer < self.orbit.radius_m:
            raise ValueError(
                f"annulus_m must satisfy 0 < inner < outer < orbit radius "
                f"({self.orbit.radius_m:.1f} m), got {self.annulus_m}"
            )
        if not 0.0 <= self.centre_jitter_m < inner:
            raise ValueError(f"centre_jitter_m must be in [0, {inner}), got {self.centre_jitter_m}")
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"image_size must be in [16, 1024], got {self.image_size}")
        if not 0.0 <= self.hidden_threshold < 1.0:
            raise ValueError(f"hidden_threshold must be in [0, 1), got {self.hidden_threshold}")
        if self.style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {self.style!r}")
        if self.texture_dir is not None:
            if self.style == "flat":
                raise ValueError("texture_dir needs style 'varied' or 'mixed'")
            photo_files(self.texture_dir)  # names the directory if it holds no photographs


@dataclass(frozen=True)
class Scene:
    """A fully drawn scene: everything the renderer needs, nothing random left."""

    seed: int
    subject: SceneObject
    others: tuple[SceneObject, ...]
    ground_colour: tuple[float, float, float]
    centre: tuple[float, float, float]
    """The orbit centre the camera circles and aims at (ENU, m)."""
    light_direction: tuple[float, float, float]
    look: Look | None = None
    """The varied style's draws (``scenes/style.py``); None: the flat style."""

    @property
    def objects(self) -> tuple[SceneObject, ...]:
        return (self.subject, *self.others)

    def metadata(self) -> dict[str, object]:
        """JSON-friendly description, stored with the views."""
        return {
            "seed": self.seed,
            "subject": self.subject.kind,
            "n_obs": sum(o.role == "obstacle" for o in self.others),
            "decoys": sum(o.role == "decoy" for o in self.others),
            "obstacles": [o.kind for o in self.others if o.role == "obstacle"],
            "props": [o.kind for o in self.others if o.role == "prop"],
            "orbit_centre_m": [round(c, 3) for c in self.centre],
            **(self.look.metadata() if self.look is not None else {}),
        }


def _colour(rng: np.random.Generator) -> tuple[float, float, float]:
    return tuple(float(c) for c in rng.uniform(0.05, 0.95, size=3))  # type: ignore[return-value]


def _shade(c: tuple[float, float, float], k: float) -> tuple[float, float, float]:
    return (c[0] * k, c[1] * k, c[2] * k)


_LYING = (0.0, math.pi / 2, 0.0)  # a cylinder or capsule turned from z onto x


def mesh_part(kind: str, size_m: float, colour: tuple[float, float, float]) -> Part:
    """The one part of a mesh object: model ``kind``, ``size_m`` along its largest side,
    standing on the ground at the object's position, tinted by ``colour`` unless NATURAL."""
    scale = mesh_scale(kind, size_m)
    return Part("mesh", (scale,), mesh_offset(kind, scale), colour, MESHES[kind].euler, kind)


def subject_parts(kind: str, rng: np.random.Generator, c: tuple[float, float, float]) -> list[Part]:
    """Primitives of a subject of ``kind``, about 4-12 m across, coloured around ``c``."""
    s = float(rng.uniform(0.85, 1.15))
    if kind in MESHES:
        return [mesh_part(kind, 8.0 * s, c)]
    if kind == "house":
        w, d, h = 5.0 * s, 4.0 * s, 3.0 * s
        roof = 0.75 * d
        return [
            Part("box", (w, d, h), (0, 0, h), c),
            Part("box", (w, roof, roof), (0, 0, 2 * h), _shade(c, 0.55), (math.pi / 4, 0, 0)),
        ]
    if kind == "plane":
        r, length = 1.2 * s, 12.0 * s
        return [
            Part("cylinder", (r, length), (0, 0, 1.6 * r), c, _LYING),
            Part("box", (1.6 * s, 7.0 * s, 0.25 * s), (0.5 * s, 0, 1.4 * r), _shade(c, 0.8)),
            Part("box", (0.9 * s, 2.8 * s, 0.2 * s), (-5.2 * s, 0, 2.0 * r), _shade(c, 0.8)),
            Part("box", (1.0 * s, 0.2 * s, 1.5 * s), (-5.2 * s, 0, 2.6 * r), _shade(c, 0.7)),
        ]
    if kind == "cube":
        a = 3.0 * s
        return [Part("box", (a, a, a), (0, 0, a), c)]
    if kind == "capsule":
        r, length = 2.0 * s, 7.0 * s
        return [Part("capsule", (r, length), (0, 0, r), c, _LYING)]
    if kind == "car":
        lx, wy, hz = 2.6 * s, 1.1 * s, 0.55 * s
        wheel = (0.45 * s, 0.35 * s)
        parts = [
            Part("box", (lx, wy, hz), (0, 0, 0.45 * s + hz), c),
            Part(
                "box",
                (1.4 * s, 1.0 * s, 0.45 * s),
                (-0.3 * s, 0, 0.45 * s + 2 * hz + 0.45 * s),
                _shade(c, 0.7),
            ),
        ]
        for fx in (-1.6 * s, 1.6 * s):
            for fy in (-wy, wy):
                parts.append(
                    Part(
                        "cylinder",
                        wheel,
                        (fx, fy, wheel[0]),
                        (0.08, 0.08, 0.08),
                        (math.pi / 2, 0, 0),
                    )
                )
        return parts
    if kind == "sphere":
        r = 3.2 * s
        return [Part("sphere", (r,), (0, 0, r), c)]
    raise ValueError(f"unknown subject kind {kind!r}; choose from {SUBJECT_KINDS}")


def obstacle_parts(
    kind: str, rng: np.random.Generator, c: tuple[float, float, float]
) -> tuple[list[Part], float]:
    """Primitives of an obstacle and its footprint radius; heights vary from 2 m to 28 m."""
    u = rng.uniform
    if kind == "building":
        a, b, h = u(2.5, 5.0), u(2.5, 5.0), u(4.0, 12.0)
        return [Part("box", (a, b, h), (0, 0, h), c)], math.hypot(a, b)
    if kind == "tower":
        a, h = u(1.5, 3.0), u(8.0, 14.0)
        return [Part("box", (a, a, h), (0, 0, h), c)], a * math.sqrt(2)
    if kind == "wall":
        a, h = u(4.0, 8.0), u(2.0, 8.0)
        return [Part("box", (a, 0.4, h), (0, 0, h), c)], a
    if kind == "silo":
        r, length = u(1.8, 3.5), u(8.0, 20.0)
        return [
            Part("cylinder", (r, length), (0, 0, length / 2), c),
            Part("sphere", (r,), (0, 0, length), _shade(c, 0.8)),
        ], r
    if kind == "pole":
        r, length = u(0.3, 0.7), u(10.0, 28.0)
        return [Part("cylinder", (r, length), (0, 0, length / 2), c)], r
    if kind == "tree":
        trunk, crown = u(3.0, 8.0), u(2.5, 5.0)
        return [
            Part("cylinder", (0.5, trunk), (0, 0, trunk / 2), (0.35, 0.22, 0.1)),
            Part("sphere", (crown,), (0, 0, trunk + 0.7 * crown), c),
        ], crown
    if kind == "rock":
        r = u(1.5, 4.0)
        return [Part("sphere", (r,), (0, 0, 0.4 * r), c)], r
    if kind == "billboard":
        a, h, post = u(3.0, 6.0), u(1.5, 3.0), u(3.0, 8.0)
        return [
            Part("box", (a, 0.2, h), (0, 0, post + h), c),
            Part("cylinder", (0.25, post), (-0.6 * a, 0, post / 2), (0.3, 0.3, 0.3)),
            Part("cylinder", (0.25, post), (0.6 * a, 0, post / 2), (0.3, 0.3, 0.3)),
        ], a
    raise ValueError(f"unknown obstacle kind {kind!r}; choose from {OBSTACLES}")


def _place(
    rng: np.random.Generator,
    radius: float,
    annulus: tuple[float, float],
    placed: list[SceneObject],
) -> tuple[float, float]:
    """A spot whose footprint lies in the annulus and (if possible) clear of earlier objects."""
    inner, outer = annulus
    lo, hi = inner + radius, max(inner + radius, outer - radius)
    best, best_gap = (0.0, 0.0), -math.inf
    for _ in range(30):
        r = math.sqrt(rng.uniform(lo * lo, hi * hi))  # uniform over the annulus' area
        a = rng.uniform(0.0, 2.0 * math.pi)
        x, y = r * math.cos(a), r * math.sin(a)
        gap = min(
            (math.hypot(x - o.x, y - o.y) - o.radius - radius for o in placed), default=math.inf
        )
        if gap > 0.5:
            return x, y
        if gap > best_gap:
            best, best_gap = (x, y), gap
    return best


def generate_scene(config: SceneConfig, seed: int) -> Scene:
    """Draw one scene; the same ``config`` and ``seed`` always give the same scene."""
    # Separate streams, so adding decoys, props or a look leaves the rest of the scene exactly
    # as it was. Their order is fixed: a new stream goes last.
    rng, decoy_rng, look_rng, prop_rng, style_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5)
    )
    kind = config.subject if config.subject is not None else SUBJECTS[rng.integers(len(SUBJECTS))]
    colour = _colour(rng)
    subject = SceneObject(
        kind,
        "subject",
        0.0,
        0.0,
        float(rng.uniform(0, 2 * math.pi)),
        tuple(subject_parts(kind, rng, NATURAL if kind in MESHES else colour)),
        7.0,
    )
    n_obs = int(rng.integers(config.n_obs[0], config.n_obs[1] + 1))
    others: list[SceneObject] = []
    for i in rng.integers(len(OBSTACLES), size=n_obs):
        parts, radius = obstacle_parts(OBSTACLES[i], rng, _colour(rng))
        x, y = _place(rng, radius, config.annulus_m, others)
        others.append(
            SceneObject(
                OBSTACLES[i],
                "obstacle",
                x,
                y,
                float(rng.uniform(0, 2 * math.pi)),
                tuple(parts),
                radius,
            )
        )
    for _ in range(config.decoys):
        c = _colour(decoy_rng)
        while np.abs(np.subtract(c, colour)).sum() < 0.6:  # "other colours": visibly different
            c = _colour(decoy_rng)
        parts = subject_parts(kind, decoy_rng, c)
        x, y = _place(decoy_rng, 6.5, config.annulus_m, others)
        others.append(
            SceneObject(
                kind, "decoy", x, y, float(decoy_rng.uniform(0, 2 * math.pi)), tuple(parts), 6.5
            )
        )
    jitter_r = config.centre_jitter_m * math.sqrt(rng.uniform())
    jitter_a = rng.uniform(0.0, 2.0 * math.pi)
    aim_height = 2.5
    centre = (jitter_r * math.cos(jitter_a), jitter_r * math.sin(jitter_a), aim_height)
    elev, azim = rng.uniform(0.5, 1.2), rng.uniform(0, 2 * math.pi)
    light = (math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev))
    ground = tuple(float(c) for c in rng.uniform(0.15, 0.75, size=3))
    look = None
    varied = config.style == "varied" or (config.style == "mixed" and style_rng.uniform() < 0.5)
    if varied:
        photos = photo_files(config.texture_dir) if config.texture_dir else ()
        look = draw_look(seed, look_rng, 1 + len(others), photos)  # props keep their textures
    for _ in range(int(prop_rng.integers(config.props[0], config.props[1] + 1))):
        prop = MESH_KINDS[int(prop_rng.integers(len(MESH_KINDS)))]
        part = mesh_part(prop, draw_size(prop_rng, *PROP_SIZE_M), NATURAL)
        radius = footprint_m(prop, part.size[0])
        x, y = _place(prop_rng, radius, config.annulus_m, others)
        yaw = float(prop_rng.uniform(0, 2 * math.pi))
        others.append(SceneObject(prop, "prop", x, y, yaw, (part,), radius))
    return Scene(seed, subject, tuple(others), ground, centre, light, look)  # type: ignore[arg-type]
