"""CPU rendering of scenes with pybullet's TinyRenderer (no display, no GPU, deterministic).

One :class:`Renderer` owns a pybullet client in DIRECT mode and holds one scene at a time, built
once and then rendered from as many camera poses as needed. The segmentation mask gives each
pixel's object, from which the subject's visible box follows; a second renderer holding the
subject alone gives the unoccluded pixel count, hence the visible fraction.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from scenes.meshes import MESHES, data_path
from scenes.style import Look, Texture, develop, texture_png
from scenes.world import NATURAL, Part, Scene, SceneObject


@contextlib.contextmanager
def _quiet_c_output():
    """pybullet's C code prints a banner straight to fds 1 and 2, which would pollute output."""
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            yield
            ctypes.CDLL(None).fflush(None)  # C stdio buffers flush to /dev/null, not later
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)


with _quiet_c_output():
    import pybullet as pb


log = logging.getLogger(__name__)

GROUND_HALF_EXTENT_M = 400.0
"""Large enough that no view at 30 degrees elevation sees past the ground's edge."""
NEAR_M, FAR_M = 1.0, 600.0


def _quat(euler: tuple[float, float, float]) -> tuple[float, float, float, float]:
    return tuple(pb.getQuaternionFromEuler(euler))  # type: ignore[return-value]


class Renderer:
    """A pybullet client that renders one scene at a time."""

    def __init__(self) -> None:
        with _quiet_c_output():
            self._client = pb.connect(pb.DIRECT)
        self._uids: dict[int, int] = {}
        self.light_direction: tuple[float, float, float] = (0.3, 0.3, 1.0)
        self.look: Look | None = None

    def close(self) -> None:
        if self._client >= 0:
            pb.disconnect(physicsClientId=self._client)
            self._client = -1

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _visual(self, part: Part) -> int:
        """A visual shape placed by its own frame, so base and links are built alike."""
        kwargs = {
            "rgbaColor": [*part.colour, 1.0],
            "visualFramePosition": part.offset,
            "visualFrameOrientation": _quat(part.euler),
            "physicsClientId": self._client,
        }
        if part.shape == "box":
            return pb.createVisualShape(pb.GEOM_BOX, halfExtents=part.size, **kwargs)
        if part.shape == "sphere":
            return pb.createVisualShape(pb.GEOM_SPHERE, radius=part.size[0], **kwargs)
        if part.shape in ("cylinder", "capsule"):
            geom = pb.GEOM_CYLINDER if part.shape == "cylinder" else pb.GEOM_CAPSULE
            return pb.createVisualShape(geom, radius=part.size[0], length=part.size[1], **kwargs)
        raise ValueError(f"unknown part shape {part.shape!r}")

    def _add_mesh(self, obj: SceneObject) -> int:
        """A pybullet_data model (``scenes.meshes``) as one body, at its part's scale and
        offset, tinted by the part's colour unless that is NATURAL."""
        part, cid = obj.parts[0], self._client
        yaw = _quat((0.0, 0.0, obj.yaw))
        offset, _ = pb.multiplyTransforms((0, 0, 0), yaw, part.offset, (0, 0, 0, 1))
        _, orientation = pb.multiplyTransforms((0, 0, 0), yaw, (0, 0, 0), _quat(part.euler))
        with _quiet_c_output():  # the URDF importer prints warnings about inertia
            uid = pb.loadURDF(
                f"{data_path()}/{MESHES[part.mesh].urdf}",
                basePosition=(obj.x + offset[0], obj.y + offset[1], offset[2]),
                baseOrientation=orientation,
                globalScaling=part.size[0],
                useFixedBase=True,
                physicsClientId=cid,
            )
        if part.colour != NATURAL:
            for link in range(-1, pb.getNumJoints(uid, physicsClientId=cid)):
                pb.changeVisualShape(uid, link, rgbaColor=[*part.colour, 1], physicsClientId=cid)
        return uid

    def _add(self, obj: SceneObject) -> int:
        """One multibody per object, so that the segmentation mask names objects, not parts."""
        if obj.parts[0].shape == "mesh":
            return self._add_mesh(obj)
        n = len(obj.parts) - 1
        return pb.createMultiBody(
            baseMass=0.0,
            baseVisualShapeIndex=self._visual(obj.parts[0]),
            basePosition=(obj.x, obj.y, 0.0),
            baseOrientation=_quat((0.0, 0.0, obj.yaw)),
            linkMasses=[0.0] * n,
            linkCollisionShapeIndices=[-1] * n,
            linkVisualShapeIndices=[self._visual(p) for p in obj.parts[1:]],
            linkPositions=[(0, 0, 0)] * n,
            linkOrientations=[(0, 0, 0, 1)] * n,
            linkInertialFramePositions=[(0, 0, 0)] * n,
            linkInertialFrameOrientations=[(0, 0, 0, 1)] * n,
            linkParentIndices=[0] * n,
            linkJointTypes=[pb.JOINT_FIXED] * n,
            linkJointAxis=[(0, 0, 1)] * n,
            physicsClientId=self._client,
        )

    def load(self, scene: Scene, *, subject_only: bool = False) -> dict[int, int]:
        """Build ``scene`` (replacing any earlier one); returns body uid -> index in objects."""
        cid = self._client
        pb.resetSimulation(physicsClientId=cid)
        self._uids = {}
        look = scene.look
        textured: list[tuple[int, int, Texture]] = []  # (uid, links, texture)
        if not subject_only:
            ground = pb.createVisualShape(
                pb.GEOM_BOX,
                halfExtents=(GROUND_HALF_EXTENT_M, GROUND_HALF_EXTENT_M, 0.05),
                rgbaColor=[*scene.ground_colour, 1.0],
                physicsClientId=cid,
            )
            uid = pb.createMultiBody(
                baseMass=0.0,
                baseVisualShapeIndex=ground,
                basePosition=(0, 0, -0.05),
                physicsClientId=cid,
            )
            if look is not None:
                textured.append((uid, 0, look.ground))
        objects = scene.objects[:1] if subject_only else scene.objects
        for index, obj in enumerate(objects):
            uid = self._add(obj)
            self._uids[uid] = index
            # Models (props, and a model subject) keep their own textures; the look drew one
            # texture or None for every other object.
            if look is None or obj.parts[0].shape == "mesh":
                continue
            if look.objects[index] is not None:
                textured.append((uid, len(obj.parts) - 1, look.objects[index]))
        # pybullet reads a texture from a file when it is loaded; the files live only as long
        # as that, so no process leaves textures on disk.
        with tempfile.TemporaryDirectory(prefix="curiosity-textures-") as tmp:
            for number, (uid, links, texture) in enumerate(textured):
                path = Path(tmp) / f"{number}.png"
                path.write_bytes(texture_png(texture))
                tid = pb.loadTexture(str(path), physicsClientId=cid)
                for link in range(-1, links):
                    pb.changeVisualShape(
                        uid, link, textureUniqueId=tid, rgbaColor=[1, 1, 1, 1], physicsClientId=cid
                    )
        self.light_direction = scene.light_direction
        # The subject-only renderer counts pixels for the visible fraction: no look needed.
        self.look = None if subject_only else look
        return dict(self._uids)

    def render(
        self,
        eye: np.ndarray,
        target: np.ndarray,
        fov_deg: float,
        size: int,
        *,
        rgb: bool = True,
        frame: int = 0,
    ) -> tuple[np.ndarray | None, np.ndarray]:
        """RGB (size, size, 3) uint8 (or None if not wanted) and the object-index mask.

        The mask holds, per pixel, the index of the object in ``scene.objects`` or -1 for the
        ground and background. With a varied look the image is developed as its camera would
        (``scenes.style.develop``; ``frame`` seeds the sensor noise).
        """
        cid = self._client
        view = pb.computeViewMatrix(
            cameraEyePosition=[float(v) for v in eye],
            cameraTargetPosition=[float(v) for v in target],
            cameraUpVector=(0, 0, 1),
            physicsClientId=cid,
        )
        proj = pb.computeProjectionMatrixFOV(
            fov=fov_deg, aspect=1.0, nearVal=NEAR_M, farVal=FAR_M, physicsClientId=cid
        )
        look = self.look
        # Every light setting is passed on every call: pybullet keeps the last value given, so
        # a flat render after a varied one would otherwise take the varied light's colour.
        light = {"lightAmbientCoeff": 0.55, "lightDiffuseCoeff": 0.5, "lightColor": [1, 1, 1]}
        if look is not None:
            light = {
                "lightAmbientCoeff": look.ambient,
                "lightDiffuseCoeff": look.diffuse,
                "lightColor": list(look.light_colour),
            }
        _, _, pixels, depth, seg = pb.getCameraImage(
            size,
            size,
            viewMatrix=view,
            projectionMatrix=proj,
            renderer=pb.ER_TINY_RENDERER,
            shadow=0,
            lightDirection=self.light_direction,
            lightSpecularCoeff=0.05,
            physicsClientId=cid,
            **light,
        )
        seg = np.asarray(seg, dtype=np.int32).reshape(size, size)
        lut = np.full(max(self._uids, default=0) + 2, -1, dtype=np.int32)
        for uid, index in self._uids.items():
            lut[uid] = index
        mask = np.where(seg >= 0, lut[np.clip(seg, -1, len(lut) - 2)], -1)
        image = None
        if rgb:
            image = np.asarray(pixels, dtype=np.uint8).reshape(size, size, 4)[:, :, :3].copy()
            if look is not None:
                buffer = np.asarray(depth, dtype=np.float64).reshape(size, size)
                # OpenGL depth buffer to metres along the view axis.
                metres = FAR_M * NEAR_M / (FAR_M - (FAR_M - NEAR_M) * buffer)
                image = develop(image, seg < 0, metres, look, frame)
        return image, mask


def mask_boxes(mask: np.ndarray, n_objects: int) -> tuple[np.ndarray, np.ndarray]:
    """Per object index: visible box (n, 4) x0 y0 x1 y1 (NaN where unseen) and pixel count."""
    boxes = np.full((n_objects, 4), np.nan)
    counts = np.bincount(mask[mask >= 0].ravel(), minlength=n_objects)[:n_objects]
    for k in np.flatnonzero(counts):
        ys, xs = np.nonzero(mask == k)
        boxes[k] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    return boxes, counts


def shoot(
    full: Renderer,
    alone: Renderer,
    eye: np.ndarray,
    target: np.ndarray,
    fov_deg: float,
    size: int,
    n_objects: int,
    frame: int = 0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """One view with its truth: (image, every object's visible box, subject's visible fraction).

    ``alone`` holds the subject only; the fraction is the subject's pixels in the full render
    over its pixels alone (``frame`` seeds a varied look's sensor noise). The second render is
    skipped when the subject is not seen at all, the common case behind an obstacle.
    """
    image, mask = full.render(eye, target, fov_deg, size, frame=frame)
    assert image is not None
    boxes, counts = mask_boxes(mask, n_objects)
    fraction = 0.0
    if counts[0]:
        _, solo = alone.render(eye, target, fov_deg, size, rgb=False)
        unoccluded = int((solo == 0).sum())
        fraction = min(1.0, counts[0] / unoccluded) if unoccluded else 0.0
    return image, boxes, fraction


def subject_box(
    boxes: np.ndarray, fraction: float, hidden_threshold: float, min_box_px: float
) -> np.ndarray | None:
    """The subject's ground-truth box, or None where an operator would say "not visible":
    less than ``hidden_threshold`` of it shows, or it is under ``min_box_px`` on a side."""
    box = boxes[0]
    if np.isnan(box[0]) or fraction < hidden_threshold:
        return None
    return box if min(box[2] - box[0], box[3] - box[1]) >= min_box_px else None
