"""Textured meshes that ship with pybullet (``pybullet_data``), as subjects and props.

The paper's subjects and obstacles are primitives in flat colours. A detector that is to work on
photographs should also see objects with irregular outlines and their own painted textures: the
duck's, the soccer ball's, the table's wood, r2d2's, the husky's and the racecar's parts. These
come in the pybullet wheel itself, so they cost no download and are always there.

Each model is stood upright (``euler``) and described by its bounds at scale 1 in that pose, so
that :mod:`scenes.world` can size and place it as plain data without loading pybullet; the
renderer (:mod:`scenes.render`) loads the URDF at the drawn scale. ``tests/test_meshes.py``
checks the bounds against pybullet's own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MeshModel:
    """One pybullet_data model, stood upright."""

    urdf: str
    """Path inside pybullet_data."""
    euler: tuple[float, float, float]
    """Roll, pitch, yaw that stand the model upright with z up (some are modelled y up)."""
    low: tuple[float, float, float]
    """Lower corner of its bounds at scale 1, upright, base at the origin (metres)."""
    high: tuple[float, float, float]
    """Upper corner of those bounds."""

    @property
    def extent(self) -> float:
        """Largest side of the bounds at scale 1: a drawn size is divided by it."""
        return max(h - lo for h, lo in zip(self.high, self.low, strict=True))


_UPRIGHT = (math.pi / 2, 0.0, 0.0)  # modelled with y up
MESHES: dict[str, MeshModel] = {
    "duck": MeshModel("duck_vhacd.urdf", _UPRIGHT, (-0.052, -0.035, 0.001), (0.038, 0.031, 0.086)),
    "teddy": MeshModel("teddy_vhacd.urdf", _UPRIGHT, (0.026, -0.068, 0.016), (0.11, 0.003, 0.117)),
    "r2d2": MeshModel("r2d2.urdf", (0.0, 0.0, 0.0), (-0.272, -0.2, -0.472), (0.272, 0.516, 0.461)),
    "racecar": MeshModel(
        "racecar/racecar.urdf", (0.0, 0.0, 0.0), (-0.052, -0.147, -0.002), (0.406, 0.147, 0.175)
    ),
    "husky": MeshModel(
        "husky/husky.urdf", (0.0, 0.0, 0.0), (-0.505, -0.346, -0.003), (0.505, 0.346, 0.405)
    ),
    "soccerball": MeshModel(
        "soccerball.urdf", (0.0, 0.0, 0.0), (-0.5, -0.5, -0.5), (0.5, 0.5, 0.5)
    ),
    # The table's collision shape is its top only; its legs stand on z = 0.
    "table": MeshModel(
        "table/table.urdf", (0.0, 0.0, 0.0), (-0.751, -0.501, 0.0), (0.751, 0.501, 0.626)
    ),
    "a1": MeshModel("a1/a1.urdf", (0.0, 0.0, 0.0), (-0.232, -0.152, -0.42), (0.232, 0.152, 0.058)),
}
MESH_KINDS = tuple(MESHES)


def mesh_scale(kind: str, size_m: float) -> float:
    """The scale at which model ``kind`` is ``size_m`` metres along its largest side."""
    return size_m / MESHES[kind].extent


def mesh_offset(kind: str, scale: float) -> tuple[float, float, float]:
    """Where the model's base goes, in the object's frame, so that the middle of its bounds is
    over the object's position and their bottom on the ground."""
    m = MESHES[kind]
    cx, cy = ((h + lo) / 2 for h, lo in zip(m.high[:2], m.low[:2], strict=True))
    return (-cx * scale, -cy * scale, -m.low[2] * scale)


def footprint_m(kind: str, scale: float) -> float:
    """Radius of the model's footprint on the ground at ``scale``."""
    m = MESHES[kind]
    return 0.5 * scale * math.hypot(m.high[0] - m.low[0], m.high[1] - m.low[1])


def data_path() -> str:
    """pybullet_data's directory (imported only when a mesh is rendered)."""
    import pybullet_data

    return pybullet_data.getDataPath()


def draw_size(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A size in metres, log-uniform in [lo, hi]: as many small props as large ones."""
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
