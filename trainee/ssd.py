"""The paper's trainee: torchvision's SSD300 (VGG16) with two classes, background and subject.

This is the slow, faithful detector: every training round back-propagates through the whole
network, so on a CPU a round takes seconds. It exists so results can be checked against the
paper's setup; the agent is trained against the fast cached-feature detector, which implements
the same :class:`~trainee.detector.Detector` protocol.

Two departures from stock torchvision, both for online training from random or weak weights:

* torchvision mines ``3 x positives`` hard negatives per image, so an image with no subject
  contributes exactly zero loss and a "no subject here" round would teach nothing. Images
  without a box here mine a fixed number of hard negatives instead.
* Gradients are clipped: a randomly initialised VGG16 without batch norm has gradient norms in
  the thousands and diverges within a few SGD steps at the usual learning rate.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the conventional name
import torchvision
from torch import Tensor
from torchvision.models.detection.ssd import SSD

from trainee.augment import AugmentConfig, augment_batch
from trainee.boxes import validate_box
from trainee.detector import Detections, View

log = logging.getLogger(__name__)


class WeightsError(ValueError):
    """A checkpoint that cannot become the base weights; the message names the file."""


@dataclass(frozen=True)
class SSDConfig:
    """Training and inference settings of :class:`SSDDetector`."""

    learning_rate: float = 1e-3
    """SGD step size; stable from random init only together with ``grad_clip_norm``."""
    momentum: float = 0.9
    weight_decay: float = 5e-4
    """The SSD paper's value; it also keeps a long flight's weights from drifting."""
    augmented_copies: int = 3
    """Augmented copies added to the view in each gradient step (batch = 1 + copies). More
    copies generalise better from one label but cost a forward/backward pass each."""
    steps_per_round: int = 1
    """Gradient steps per training round, each on freshly augmented copies."""
    grad_clip_norm: float | None = 10.0
    """Largest total gradient norm per step; None disables clipping."""
    negatives_per_empty_image: int = 24
    """Hard negatives mined from an image without a subject (see the module docstring). It also
    counts as ``negatives_per_empty_image / 3`` positives when the loss is normalised, so a
    negative round weighs about as much as a positive one."""
    score_threshold: float = 0.01
    """Scores below this are dropped inside the model, before NMS (torchvision's default)."""
    detections_per_image: int = 100
    """Most detections kept per image after NMS."""
    detect_batch_size: int = 8
    """Views per forward pass in :meth:`SSDDetector.detect`, to bound memory."""
    weights: str | None = None
    """A user's checkpoint (a 2-class ``ssd300_vgg16`` state dict, optionally under a
    ``"state_dict"`` or ``"model"`` key) to use as base weights; None: random init."""
    seed: int = 0
    """Seeds the random init and the augmentation, so two detectors with one config agree."""
    device: str = "cpu"
    """Torch device, e.g. ``"cpu"`` or ``"cuda"``."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if self.augmented_copies < 0:
            raise ValueError(f"augmented_copies must be >= 0, got {self.augmented_copies}")
        if self.steps_per_round < 1:
            raise ValueError(f"steps_per_round must be >= 1, got {self.steps_per_round}")
        if self.learning_rate <= 0.0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")
        if self.detect_batch_size < 1:
            raise ValueError(f"detect_batch_size must be >= 1, got {self.detect_batch_size}")


def build_model(config: SSDConfig) -> SSD:
    """A 2-class SSD300 with random weights (seeded, without touching the global torch RNG)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = torchvision.models.detection.ssd300_vgg16(
            weights=None,
            weights_backbone=None,
            num_classes=2,
            score_thresh=config.score_threshold,
            detections_per_img=config.detections_per_image,
        )
    model.compute_loss = functools.partial(_loss, model, config.negatives_per_empty_image)
    return model


def read_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """The state dict in ``path``, or :class:`WeightsError` saying why it is unusable."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"SSD weights file {str(path)!r} does not exist")
    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsError(
            f"SSD weights file {str(path)!r} is not a torch checkpoint: {exc}"
        ) from exc
    if isinstance(loaded, dict):
        for key in ("state_dict", "model"):
            if isinstance(loaded.get(key), dict):
                loaded = loaded[key]
                break
    if not (
        isinstance(loaded, dict)
        and loaded
        and all(isinstance(k, str) and isinstance(v, Tensor) for k, v in loaded.items())
    ):
        raise WeightsError(f"SSD weights file {str(path)!r} does not hold a state dict of tensors")
    return loaded


class SSDDetector:
    """Online SSD300 trainee implementing :class:`~trainee.detector.Detector`."""

    def __init__(self, config: SSDConfig | None = None) -> None:
        self.config = config or SSDConfig()
        self.device = torch.device(self.config.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(
                f"SSD device {self.config.device!r} requested but CUDA is unavailable"
            )
        # Read the checkpoint first: a bad path should fail before the slow model build.
        state = None if self.config.weights is None else read_checkpoint(self.config.weights)
        self.model = build_model(self.config)
        if state is not None:
            try:
                self.model.load_state_dict(state, strict=True)
            except RuntimeError as exc:
                raise WeightsError(
                    f"SSD weights file {self.config.weights!r} does not fit a 2-class "
                    f"ssd300_vgg16: {exc}"
                ) from exc
            log.info("SSD base weights loaded from %s", self.config.weights)
        self.model.to(self.device)
        self._base_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self._rng = np.random.default_rng(self.config.seed)
        self._views: np.ndarray | None = None
        self._optimizer = self._new_optimizer()

    def _new_optimizer(self) -> torch.optim.SGD:
        return torch.optim.SGD(
            self.model.parameters(),
            lr=self.config.learning_rate,
            momentum=self.config.momentum,
            weight_decay=self.config.weight_decay,
        )

    def reset(self, seed: int | None = None) -> None:
        """Restore the base weights and drop the momentum, which belongs to the old episode.

        With a ``seed`` the augmentation RNG restarts from it, so the episode is repeatable;
        without one it is not rewound, so successive episodes see different copies.
        """
        self.model.load_state_dict(self._base_state)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._optimizer = self._new_optimizer()

    def prepare(self, views: np.ndarray) -> None:
        views = np.asarray(views)
        if views.ndim != 4 or views.shape[-1] != 3 or views.dtype != np.uint8:
            raise ValueError(
                f"views must be (N, H, W, 3) uint8, got shape {views.shape} dtype {views.dtype}"
            )
        self._views = views

    def training_round(self, view: View, box: np.ndarray | None) -> float:
        image = self._image(view)
        height, width = image.shape[:2]
        label = None if box is None else validate_box(box, width, height)
        n = 1 + self.config.augmented_copies
        self.model.train()
        losses: list[float] = []
        for _ in range(self.config.steps_per_round):
            images, boxes = augment_batch(image, label, n, self._rng, self.config.augment)
            inputs = [self._tensor(im) for im in images]
            targets = [self._target(b) for b in boxes]
            loss_dict = self.model(inputs, targets)
            loss = sum(loss_dict.values())
            self._optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if self.config.grad_clip_norm is not None:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.grad_clip_norm)
            self._optimizer.step()
            losses.append(float(loss.detach()))
        mean = float(np.mean(losses))
        log.debug("SSD round: %d images x %d steps, loss %.4f", n, len(losses), mean)
        return mean

    def detect(
        self, views: Sequence[View] | np.ndarray, threshold: float = 0.0
    ) -> list[Detections]:
        if isinstance(views, np.ndarray) and views.ndim == 3 and views.dtype == np.uint8:
            raise ValueError("detect takes a sequence of views; wrap a single image in a list")
        images = [self._image(v) for v in views]
        self.model.eval()
        results: list[Detections] = []
        step = self.config.detect_batch_size
        with torch.no_grad():
            for start in range(0, len(images), step):
                chunk = images[start : start + step]
                outputs = self.model([self._tensor(im) for im in chunk])
                results.extend(
                    _detections(out, im.shape[1], im.shape[0], threshold)
                    for out, im in zip(outputs, chunk, strict=True)
                )
        return results

    def _image(self, view: View) -> np.ndarray:
        if isinstance(view, (int, np.integer)):
            if self._views is None:
                raise RuntimeError("a view index was given before prepare() registered views")
            return self._views[int(view)]
        image = np.asarray(view)
        if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise ValueError(
                f"a view must be an index or an (H, W, 3) uint8 RGB image, got shape "
                f"{image.shape} dtype {image.dtype}"
            )
        return image

    def _tensor(self, image: np.ndarray) -> Tensor:
        arr = np.ascontiguousarray(image)
        if not arr.flags.writeable:  # torch refuses to wrap read-only memory (exploration spaces)
            arr = arr.copy()
        chw = torch.from_numpy(arr).permute(2, 0, 1)
        return chw.to(self.device, dtype=torch.float32).div_(255.0)

    def _target(self, box: np.ndarray | None) -> dict[str, Tensor]:
        if box is None:
            boxes = torch.zeros((0, 4), dtype=torch.float32)
            labels = torch.zeros(0, dtype=torch.int64)
        else:
            boxes = torch.as_tensor(np.asarray(box).reshape(1, 4), dtype=torch.float32)
            labels = torch.ones(1, dtype=torch.int64)
        return {"boxes": boxes.to(self.device), "labels": labels.to(self.device)}


def _detections(output: dict[str, Tensor], width: int, height: int, threshold: float) -> Detections:
    """Subject detections from one torchvision output, clipped, thresholded and sorted."""
    keep = output["labels"] == 1
    boxes = output["boxes"][keep].detach().cpu().double().numpy().reshape(-1, 4)
    scores = output["scores"][keep].detach().cpu().double().numpy().reshape(-1)
    boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0.0, float(width))
    boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0.0, float(height))
    order = np.argsort(-scores, kind="stable")
    return Detections(boxes[order], scores[order]).above(threshold)


def _loss(
    model: SSD,
    negatives_per_empty_image: int,
    targets: list[dict[str, Tensor]],
    head_outputs: dict[str, Tensor],
    anchors: list[Tensor],
    matched_idxs: list[Tensor],
) -> dict[str, Tensor]:
    """torchvision's ``SSD.compute_loss``, but images without a subject still mine negatives."""
    bbox_regression = head_outputs["bbox_regression"]
    cls_logits = head_outputs["cls_logits"]
    num_foreground = 0
    bbox_loss = []
    cls_targets = []
    for target, regression, image_anchors, matched in zip(
        targets, bbox_regression, anchors, matched_idxs, strict=True
    ):
        foreground = torch.where(matched >= 0)[0]
        foreground_matched = matched[foreground]
        num_foreground += foreground_matched.numel()
        encoded = model.box_coder.encode_single(
            target["boxes"][foreground_matched], image_anchors[foreground]
        )
        bbox_loss.append(F.smooth_l1_loss(regression[foreground], encoded, reduction="sum"))
        classes = torch.zeros(
            cls_logits.size(1), dtype=target["labels"].dtype, device=target["labels"].device
        )
        classes[foreground] = target["labels"][foreground_matched]
        cls_targets.append(classes)
    cls_target = torch.stack(cls_targets)
    num_classes = cls_logits.size(-1)
    cls_loss = F.cross_entropy(
        cls_logits.view(-1, num_classes), cls_target.view(-1), reduction="none"
    ).view(cls_target.size())

    is_foreground = cls_target > 0
    positives = is_foreground.sum(1, keepdim=True)
    empty = positives == 0
    num_negative = torch.where(
        empty,
        torch.full_like(positives, negatives_per_empty_image, dtype=torch.float32),
        model.neg_to_pos_ratio * positives,
    )
    negative_loss = cls_loss.clone()
    negative_loss[is_foreground] = -float("inf")
    _, order = negative_loss.sort(1, descending=True)
    is_background = order.sort(1)[1] < num_negative

    empty_weight = negatives_per_empty_image / model.neg_to_pos_ratio
    normaliser = max(1.0, num_foreground + empty_weight * int(empty.sum()))
    return {
        "bbox_regression": torch.stack(bbox_loss).sum() / normaliser,
        "classification": (cls_loss[is_foreground].sum() + cls_loss[is_background].sum())
        / normaliser,
    }
