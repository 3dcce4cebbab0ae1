"""How a scene is photographed: the flat style of the paper's renders, or a varied one.

The flat style is what the generator always drew: flat colours on a flat ground under a white
light, an ideal camera at the orbit's 30 degrees. A detector and an agent that learn from it
learn one kind of picture. The ``varied`` style draws, per scene, what the real world varies
(domain randomisation, Tobin et al., IROS 2017):

- textures on the ground, the obstacles and the subject: procedural ones (value noise between
  two colours, stripes, bricks, checks), or tiles cut from the photographs in a directory the
  user names (``SceneConfig.texture_dir``);
- the light's colour and strength, a sky colour, haze with distance;
- the camera: elevation around the orbit's 30 degrees (down to near the ground, as real rings
  are), standoff, and field of view, so the subject spans about 8 px to most of the frame;
- motion blur along the orbit, sensor noise and JPEG compression like the SITL camera's.

Every value is drawn in :func:`draw_look` from its own stream of the scene's seed (one of
``generate_scene``'s), apart from the flat scene's draws, so the flat style stays bit for bit
what it was and the same seed always gives the same look. Pixels are developed in
:func:`develop`, with noise seeded by the scene and the frame, so a view renders the same
every time.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from orbit.jpeg import encode_jpeg

STYLES = ("flat", "varied", "mixed")
TEXTURE_KINDS = ("noise", "stripes", "bricks", "checks")
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")


@dataclass(frozen=True)
class Texture:
    """One texture, drawn as data: made into pixels (and a file pybullet loads) on use."""

    kind: str
    """One of TEXTURE_KINDS, or "photo" (a tile of ``photo``)."""
    seed: int
    colours: tuple[tuple[float, float, float], tuple[float, float, float]]
    """The two colours a procedural texture blends (RGB in [0, 1])."""
    size: int
    """Side of the texture in pixels."""
    photo: str = ""
    """The photograph a "photo" tile is cut from."""
    repeat: int = 1
    """Tiles of the pattern across the texture: the ground is one face 800 m wide, so its
    pattern repeats to show detail at the subject's scale."""


@dataclass(frozen=True)
class Look:
    """Everything the varied style drew for one scene."""

    seed: int
    ground: Texture
    objects: tuple[Texture | None, ...]
    """Per object (subject first): its texture, or None to keep its flat colours."""
    light_colour: tuple[float, float, float]
    ambient: float
    diffuse: float
    sky: tuple[float, float, float]
    haze: float
    """Share of the haze colour (the sky's) at 100 m; more further away."""
    elevation_deg: float
    distance_m: float
    fov_deg: float
    blur_px: int
    """Length of the horizontal motion-blur kernel (1: none)."""
    noise: float
    """Standard deviation of the sensor noise, in 8-bit levels."""
    jpeg_quality: int

    def metadata(self) -> dict[str, object]:
        return {
            "style": "varied",
            "elevation_deg": round(self.elevation_deg, 2),
            "distance_m": round(self.distance_m, 2),
            "fov_deg": round(self.fov_deg, 2),
            "haze": round(self.haze, 3),
            "blur_px": self.blur_px,
            "noise": round(self.noise, 2),
            "jpeg_quality": self.jpeg_quality,
            "textured_objects": sum(t is not None for t in self.objects),
        }


def photo_files(directory: str) -> tuple[str, ...]:
    """The photographs in ``directory`` (searched recursively, sorted, so a seed picks the same
    one on every machine); ValueError naming the directory if it holds none."""
    root = Path(directory)
    if not root.is_dir():
        raise ValueError(f"texture_dir {directory} is not a directory")
    files = sorted(str(p) for p in root.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES)
    if not files:
        raise ValueError(f"texture_dir {directory} holds no .jpg or .png photographs")
    return tuple(files)


def _colour(rng: np.random.Generator, lo: float = 0.05, hi: float = 0.95) -> tuple:
    return tuple(float(c) for c in rng.uniform(lo, hi, size=3))


def _texture(
    rng: np.random.Generator, size: int, photos: tuple[str, ...], repeat: int = 1
) -> Texture:
    seed = int(rng.integers(2**31))
    colours = (_colour(rng), _colour(rng))
    if photos and rng.uniform() < 0.7:
        photo = photos[int(rng.integers(len(photos)))]
        return Texture("photo", seed, colours, size, photo, repeat)
    kind = TEXTURE_KINDS[int(rng.integers(len(TEXTURE_KINDS)))]
    return Texture(kind, seed, colours, size, repeat=repeat)


def draw_look(
    seed: int, rng: np.random.Generator, n_objects: int, photos: tuple[str, ...] = ()
) -> Look:
    """The varied look of the scene of ``seed`` with ``n_objects`` objects, drawn from ``rng``
    (the look's own stream of that seed: ``scenes.world.generate_scene`` owns the streams)."""
    ground = _texture(rng, 1024, photos, repeat=16)
    objects = tuple(
        _texture(rng, 128, photos) if rng.uniform() < 0.7 else None for _ in range(n_objects)
    )
    warmth = rng.uniform(-0.15, 0.15)
    light = (1.0 + warmth, 1.0, 1.0 - warmth)
    sky = _colour(rng, 0.55, 0.95)
    # The elevation is drawn around the orbit's 30 degrees, with a tail towards the ground
    # (real photo rings are near 0 degrees).
    elevation = float(np.clip(rng.normal(28.0, 10.0), 4.0, 60.0))
    distance = float(rng.uniform(45.0, 90.0))
    # The frame's width at the subject, log-uniform over 12-70 m: a 4-12 m subject spans
    # about 8 px to most of a 128 px view.
    width = math.exp(rng.uniform(math.log(12.0), math.log(70.0)))
    fov = math.degrees(2.0 * math.atan(width / (2.0 * distance)))
    return Look(
        seed=seed,
        ground=ground,
        objects=objects,
        light_colour=light,
        ambient=float(rng.uniform(0.35, 0.7)),
        diffuse=float(rng.uniform(0.3, 0.7)),
        sky=sky,
        haze=float(rng.uniform(0.0, 0.35)),
        elevation_deg=elevation,
        distance_m=distance,
        fov_deg=fov,
        blur_px=int(rng.choice([1, 1, 3, 5])),
        noise=float(rng.uniform(0.0, 6.0)),
        jpeg_quality=int(rng.integers(40, 96)),
    )


def texture_pixels(texture: Texture) -> np.ndarray:
    """(size, size, 3) uint8 RGB pixels of ``texture``."""
    if texture.repeat > 1:
        tile = dataclasses.replace(texture, size=texture.size // texture.repeat, repeat=1)
        return np.tile(texture_pixels(tile), (texture.repeat, texture.repeat, 1))
    rng = np.random.default_rng(texture.seed)
    n = texture.size
    if texture.kind == "photo":
        return _photo_tile(texture.photo, n, rng)
    y, x = np.mgrid[0:n, 0:n] / n
    if texture.kind == "noise":
        t = np.zeros((n, n))
        for octave in range(4):  # value noise: coarse to fine, each half as strong
            cells = 4 * 2**octave
            grid = rng.uniform(size=(cells, cells)).astype(np.float32)
            t += cv2.resize(grid, (n, n), interpolation=cv2.INTER_CUBIC) / 2**octave
        t = (t - t.min()) / max(np.ptp(t), 1e-6)
    elif texture.kind == "stripes":
        period, angle = rng.uniform(4, 16), rng.uniform(0, math.pi)
        t = 0.5 + 0.5 * np.sin(2 * math.pi * period * (x * math.cos(angle) + y * math.sin(angle)))
    elif texture.kind == "bricks":
        rows = int(rng.integers(6, 20))
        row = np.floor(y * rows)
        shifted = x * rows / 2 + 0.5 * (row % 2)
        mortar = (np.abs(y * rows - np.round(y * rows)) < 0.08) | (
            np.abs(shifted - np.round(shifted)) < 0.04
        )
        t = np.where(mortar, 1.0, 0.25 * rng.uniform(size=(rows, 1))[row.astype(int), 0])
    elif texture.kind == "checks":
        cells = int(rng.integers(2, 10))
        t = ((np.floor(x * cells) + np.floor(y * cells)) % 2).astype(np.float64)
    else:
        raise ValueError(f"unknown texture kind {texture.kind!r}")
    a, b = (np.asarray(c) for c in texture.colours)
    rgb = a * (1 - t[..., None]) + b * t[..., None]
    return np.clip(rgb * 255, 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=64)
def _photo(path: str) -> np.ndarray:
    image = cv2.imread(path, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"texture photograph {path} cannot be read")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _photo_tile(path: str, size: int, rng: np.random.Generator) -> np.ndarray:
    """A square tile of a third to all of the photograph's shorter side, at ``size`` px."""
    photo = _photo(path)
    h, w = photo.shape[:2]
    side = int(min(h, w) * rng.uniform(0.33, 1.0))
    y0, x0 = int(rng.integers(h - side + 1)), int(rng.integers(w - side + 1))
    return cv2.resize(photo[y0 : y0 + side, x0 : x0 + side], (size, size), cv2.INTER_AREA)


@functools.lru_cache(maxsize=32)
def texture_png(texture: Texture) -> bytes:
    """``texture`` encoded as PNG, for pybullet's ``loadTexture``, which reads only files.

    Kept in memory, not in a directory of files: a process that is killed (a Ray actor, a
    pool worker, which skip ``atexit``) would leave such a directory behind, and training
    draws new textures every episode, so the directories grew to hundreds of MB each."""
    pixels = cv2.cvtColor(texture_pixels(texture), cv2.COLOR_RGB2BGR)
    ok, png = cv2.imencode(".png", pixels)
    if not ok:
        raise ValueError(f"texture {texture.kind} cannot be encoded as PNG")
    return png.tobytes()


def develop(
    image: np.ndarray, sky: np.ndarray, depth_m: np.ndarray, look: Look, frame: int
) -> np.ndarray:
    """The camera's picture of a rendered ``image``: the sky where nothing was hit (``sky``
    mask), haze growing with ``depth_m``, motion blur, sensor noise and JPEG compression. The
    noise is seeded by the scene and ``frame``, so a view develops the same every time."""
    out = image.astype(np.float32)
    haze_colour = np.asarray(look.sky, dtype=np.float32) * 255
    out[sky] = haze_colour
    # Beer-Lambert: the share of haze at depth z is 1 - exp(-k z), ``look.haze`` at 100 m.
    k = -math.log(1.0 - look.haze) / 100.0 if look.haze > 0 else 0.0
    share = (1.0 - np.exp(-k * depth_m))[..., None]
    out = out * (1 - share) + haze_colour * share
    if look.blur_px > 1:
        kernel = np.full((1, look.blur_px), 1.0 / look.blur_px, dtype=np.float32)
        out = cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REFLECT)
    rng = np.random.default_rng((look.seed, frame))
    out += rng.normal(0.0, look.noise, size=out.shape).astype(np.float32)
    jpeg = encode_jpeg(np.clip(out, 0, 255).astype(np.uint8), look.jpeg_quality)
    decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)
