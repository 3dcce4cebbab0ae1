"""The trainee's detectors built on the small CenterNet: ``fast`` (cached features) and ``naive``.

``fast`` is what makes agent training affordable. Its backbone is frozen at the pretrained
weights, so the features of an episode's 30 views, and of a fixed set of augmented copies of each,
are computed once in :meth:`CenterNetDetector.prepare`, and so is the size prior's box for
every cell of every view (``trainee/size_prior.py``). A training round is then a few gradient
steps of the light head on cached features, and AP over the whole exploration space is one head
pass over 30 cached feature maps.

``naive`` is the same network trained end to end on full images, with fresh augmentations each
round and no cache: the reference that the speed-up is measured against, and the choice when the
backbone itself should adapt.

Replay: each round also revisits one copy of each of up to ``replay_per_round`` earlier events
(view and label). Online rounds on one view at a time otherwise pull the head towards whatever
it saw last: a single "no subject" round on an obstructed view would erase the subject
everywhere. The replay keeps the latest event of each of the last ``replay_size`` views, not
the last events: an agent that stays a dozen rounds on one view would otherwise push every
earlier label out of it. ClickBAIT trains only on the current view; replay is our addition,
and ``replay_per_round = 0`` restores the original behaviour.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from trainee.augment import (
    IDENTITY,
    AugmentConfig,
    apply_affine,
    augment_batch,
    colour_jitter,
    random_affine,
    transform_box,
)
from trainee.backbone import Backbone
from trainee.boxes import validate_box
from trainee.centernet import (
    STRIDE,
    Head,
    box_loss,
    centre_cell,
    channels_last,
    decode,
    focal_loss,
    make_targets,
    to_tensor,
)
from trainee.detector import Detections, View
from trainee.head_grad import loss_and_grads
from trainee.size_prior import SizePrior
from trainee.weights import load_centernet, load_size_prior

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CenterNetConfig:
    """Online training of the small CenterNet."""

    mode: str = "cached"
    """"cached" (the fast detector: frozen backbone, per-episode feature cache) or "full"
    (the naive reference: the whole network trained on images, nothing cached)."""
    weights: str = "builtin"
    """"builtin" (the pretrained weights shipped with the package), "random", or a file path."""
    copies: int = 4
    """Images per training event: the view itself plus ``copies - 1`` augmented copies. A
    strategy that labels one view and trains on it 99 times sees only these images of it, so
    sparse labelling gains most: on 30 validation episodes (sizes always learnt) 4 copies
    against 2 raise P_100 of ``ask1stay99gap0`` by 0.02 and orbit's by 0.01. Each copy is one
    more backbone pass over the views in ``prepare`` (2 copies 0.10 s, 4 copies 0.22 s)."""
    steps_per_round: int = 2
    """Gradient steps per training round."""
    lr: float = 2e-3
    """Adam learning rate of online training."""
    backbone_lr_scale: float = 0.1
    """In "full" mode, the backbone's learning rate as a fraction of ``lr``. The real-image
    trunk trained at the head's rate forgot its features within 20 rounds (AP on a rendered
    orbit 0.16 to 0.10, against 1.00 at a tenth of the rate and 0.77 with the backbone
    frozen)."""
    box_views: int | None = None
    """Views with a box that the replay must hold before online rounds train the head's
    box-size branch and detection uses it (0: from the first label; None: never, the base
    sizes scaled by ``size_from_label`` draw every box). Sizes learnt from one labelled view
    fit that view and come out wrong where the subject turns, and tracked boxes are less
    exact than the operator's. With the real-image base model, learnt sizes switched in after
    a 30-view tracked sweep ended the real ring at AP 0.79-0.86 on two of three starts where
    the scaled base sizes kept 0.99-1.00, and with exact labels all round they fit the subject
    no better (mean IoU 0.79 against 0.80; docs/experiments/2026-12-18-real-trainee.md)."""
    size_from_label: bool = True
    """While the box branch is held (``box_views``), scale the base sizes to the subject: add
    the mean, over the replay's boxed events, of each label's log width and height minus the
    base sizes at its centre cell. One operator box then sets the scale of every detection,
    at any subject size (``size_tolerance`` keeps one label's noise out). Before it, the base
    sizes (fitted to the renders' 10-60 px objects) drew a subject filling the frame at a
    third of its size, and no detection reached IoU 0.5 until 10 views carried a box."""
    size_tolerance: float = 0.2
    """How far (log width and height) the base sizes miss at one view of a subject they are
    right about on average: the spread measured on rendered orbits (0.1-0.2, up to 0.5 where a
    subject turns). ``size_from_label`` ignores that much of the labels' mean residual, less
    as labels accumulate; a bias of 0.34 (a 24 px subject on a real ring) still moves every
    box. Without it, one label's own noise went into every view: after one box and 20 rounds,
    AP fell from 0.73 to 0.62 on rendered orbits and from 0.98 to 0.86 on the real ring (0.3:
    renders 0.76, the ring at drone scale 0.73 against 0.80; docs/trainee.md)."""
    size_prior: bool = True
    """While sizes are held (``box_views``), draw the boxes with the base weights' size prior
    (``trainee/size_prior.py``: the sizes read from each cell's 3x3 neighbourhood) instead of
    the head's own pretrained box branch. With few labels, most misses were detections on the
    subject drawn the wrong size, and the prior draws them closer to the truth. False: the
    head's branch (the trainee before the prior; also weights files that lack one)."""
    probe_steps: int = 20
    """Gradient steps with a box in the replay before the head's hidden layer learns; until
    then only its output layers do: linear probing before fine-tuning (LP-FT, Kumar et al.,
    ICLR 2022).
    Fine-tuning the hidden layer from the first box, while the output layer still scored the
    base model's many false positives, first distorted the features: on SITL surveys, 3 rounds
    on one true box took AP over the 30 views from 0.37 to 0.23, and orbit and jump 10 fell up
    to 0.15 below their running peak before recovering. Held for 20 steps (10 rounds), the
    fall was under 0.02 and AP 30 rounds on was within 0.02 (docs/experiments/
    2026-12-19-first-rounds.md). 0 trains the hidden layer from the first box."""
    replay_size: int = 30
    """Earlier views (``per_view``) or events (``recent``) remembered for replay."""
    replay_keep: str = "per_view"
    """Which earlier events the replay keeps: "recent" (the last ``replay_size`` events) or
    "per_view" (the latest event of each of the last ``replay_size`` views named by index, so
    that many rounds on one view do not push every other view out of memory)."""
    replay_per_round: int = 4
    """Earlier events revisited in each round (0: train on the current view only)."""
    top_k: int = 10
    """Most detections kept per image."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """How augmented copies are drawn."""

    def __post_init__(self) -> None:
        if self.mode not in ("cached", "full"):
            raise ValueError(f"mode must be 'cached' or 'full', got {self.mode!r}")
        if self.copies < 1 or self.steps_per_round < 1 or self.top_k < 1:
            raise ValueError("copies, steps_per_round and top_k must be >= 1")
        if not self.lr > 0.0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.backbone_lr_scale < 0.0:
            raise ValueError(f"backbone_lr_scale must be >= 0, got {self.backbone_lr_scale}")
        if self.box_views is not None and self.box_views < 0:
            raise ValueError(f"box_views must be >= 0 or None, got {self.box_views}")
        if self.size_tolerance < 0.0:
            raise ValueError(f"size_tolerance must be >= 0, got {self.size_tolerance}")
        if self.probe_steps < 0:
            raise ValueError(f"probe_steps must be >= 0, got {self.probe_steps}")
        if self.replay_size < 0 or self.replay_per_round < 0:
            raise ValueError("replay_size and replay_per_round must be >= 0")
        if self.replay_keep not in ("recent", "per_view"):
            raise ValueError(
                f"replay_keep must be 'recent' or 'per_view', got {self.replay_keep!r}"
            )


@dataclass
class _Event:
    """A remembered training event: its network inputs and its labels, copy by copy."""

    inputs: torch.Tensor
    """Cached features (copies, h, w, C) in cached mode, images (copies, 3, H, W) in full mode."""
    boxes: list[np.ndarray]
    """Per copy a (0 or 1, 4) array: the label as it lands on that copy."""
    size_residual: np.ndarray | None = None
    """(2,) log width and log height of the label minus the sizes the base model draws at its
    centre cell (on the view itself): how much larger or smaller this subject is than the base
    model thinks. None for a "no subject" event."""


class _Replay:
    """Earlier events for replay, oldest first: the last ``size`` events, or with ``per_view``
    the latest event of each of the last ``size`` views named by index (an image event, which
    has no index, is always kept as its own entry)."""

    def __init__(self, size: int, per_view: bool) -> None:
        self.size, self.per_view = size, per_view
        self._events: OrderedDict[tuple[str, int], _Event] = OrderedDict()
        self._count = 0

    def add(self, view: View, event: _Event) -> None:
        if self.size == 0:
            return
        indexed = self.per_view and isinstance(view, int | np.integer)
        key = ("view", int(view)) if indexed else ("event", self._count)
        self._count += 1
        self._events.pop(key, None)
        self._events[key] = event
        while len(self._events) > self.size:
            self._events.popitem(last=False)

    def events(self) -> list[_Event]:
        return list(self._events.values())

    def boxed_views(self) -> int:
        """Remembered events whose label is a box (on their first copy, the view itself)."""
        return sum(1 for e in self._events.values() if len(e.boxes[0]))

    def size_offset(self, tolerance: float) -> np.ndarray:
        """(2,) the correction that scales the base model's boxes to this subject: the mean size
        residual of the remembered boxed events, shrunk towards zero by ``tolerance / sqrt(n)``
        for n events (soft thresholding; zeros when there are none). The base sizes miss by
        about ``tolerance`` at any one view, so one label's residual is mostly that view's
        noise unless it is larger: only a bias beyond the noise moves every box."""
        residuals = [e.size_residual for e in self._events.values() if e.size_residual is not None]
        if not residuals:
            return np.zeros(2)
        mean, noise = np.mean(residuals, axis=0), tolerance / np.sqrt(len(residuals))
        return np.sign(mean) * np.maximum(np.abs(mean) - noise, 0.0)

    def copy(self) -> _Replay:
        other = _Replay(self.size, self.per_view)
        other._events, other._count = OrderedDict(self._events), self._count
        return other

    def __len__(self) -> int:
        return len(self._events)

    def to_state(self) -> dict:
        """Plain tensors, lists and numbers (a ``weights_only`` torch file can hold them)."""
        return {
            "size": self.size,
            "per_view": self.per_view,
            "count": self._count,
            "keys": [list(k) for k in self._events],
            "inputs": [e.inputs for e in self._events.values()],
            "boxes": [[torch.from_numpy(b) for b in e.boxes] for e in self._events.values()],
            "size_residuals": [
                None if e.size_residual is None else torch.from_numpy(e.size_residual)
                for e in self._events.values()
            ],
        }

    @classmethod
    def from_state(cls, state: dict) -> _Replay:
        replay = cls(int(state["size"]), bool(state["per_view"]))
        replay._count = int(state["count"])
        rows = zip(
            state["keys"], state["inputs"], state["boxes"], state["size_residuals"], strict=True
        )
        for key, inputs, boxes, residual in rows:
            event = _Event(
                inputs,
                [np.asarray(b.numpy(), dtype=np.float64) for b in boxes],
                None if residual is None else np.asarray(residual.numpy(), dtype=np.float64),
            )
            replay._events[(str(key[0]), int(key[1]))] = event
        return replay


class CenterNetDetector:
    """The small CenterNet as an online detector; see the module docstring for the two modes."""

    def __init__(self, config: CenterNetConfig | None = None) -> None:
        self.config = config or CenterNetConfig()
        self.backbone, self.head = Backbone(), Head()
        self.size_prior: SizePrior | None = None
        if self.config.weights != "random":
            path = None if self.config.weights == "builtin" else Path(self.config.weights)
            load_centernet(self.backbone, self.head, path)
            if self.config.size_prior:
                self.size_prior = load_size_prior(path)
        elif self.config.size_prior:
            self.size_prior = SizePrior().eval()
        self._base = (
            copy.deepcopy(self.backbone.state_dict()),
            copy.deepcopy(self.head.state_dict()),
        )
        self._views: np.ndarray | None = None
        self._features: torch.Tensor | None = None  # (N, h, w, C): the views as they are
        self._prior_boxes: torch.Tensor | None = None  # (N, h, w, 4): the prior on them
        self._copy_features = torch.zeros(0)  # (N, copies, h, w, C): views and their copies
        self._matrices = np.zeros((0, 0, 2, 3))  # (N, copies, 2, 3): each copy's affine
        self.reset()

    @property
    def cached(self) -> bool:
        return self.config.mode == "cached"

    def reset(self, seed: int | None = None) -> None:
        self.backbone.load_state_dict(self._base[0])
        self.head.load_state_dict(self._base[1])
        self.backbone.train(False)
        for p in self.backbone.parameters():
            p.requires_grad_(not self.cached)
        # fused: one kernel updates every tensor; on these tiny heads Adam's per-tensor Python
        # overhead was otherwise a sixth of a training round.
        groups = [{"params": list(self.head.parameters())}]
        if not self.cached:
            lr = self.config.lr * self.config.backbone_lr_scale
            groups.append({"params": list(self.backbone.parameters()), "lr": lr})
        self._optimizer = torch.optim.Adam(groups, lr=self.config.lr, fused=True)
        self._replay = _Replay(self.config.replay_size, self.config.replay_keep == "per_view")
        self._boxed_steps = 0  # gradient steps taken with a box in the replay (probe_steps)
        self._seed = int(np.random.SeedSequence(seed).generate_state(1)[0])
        self._rng = np.random.default_rng(self._seed)

    def snapshot(self) -> dict:
        """Everything a training round changes, so a look-ahead can try one and undo it."""
        state = {
            "head": copy.deepcopy(self.head.state_dict()),
            "optimizer": copy.deepcopy(self._optimizer.state_dict()),
            "replay": self._replay.copy(),
            "rng": copy.deepcopy(self._rng.bit_generator.state),
            "boxed_steps": self._boxed_steps,
        }
        if not self.cached:
            state["backbone"] = copy.deepcopy(self.backbone.state_dict())
        return state

    def restore(self, state: dict) -> None:
        """Undo every training round since :meth:`snapshot` returned ``state``."""
        self.head.load_state_dict(state["head"])
        if "backbone" in state:
            self.backbone.load_state_dict(state["backbone"])
        # A copy: load_state_dict keeps the very moment tensors it is given (same dtype and
        # device), which the next Adam step would update in place, corrupting ``state`` for
        # the next restore.
        self._optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self._replay = state["replay"].copy()
        self._rng.bit_generator.state = state["rng"]
        self._boxed_steps = int(state["boxed_steps"])

    def state(self) -> dict:
        """What training changed (:meth:`snapshot`) in plain tensors, lists and numbers, with
        the config it applies to: a flight's resume file (``torch.save``; read back with
        ``weights_only=True``)."""
        state = self.snapshot()
        state["replay"] = state["replay"].to_state()
        state["config"] = dataclasses.asdict(self.config)
        return state

    def load_state(self, state: dict) -> None:
        """Continue from :meth:`state`; ValueError if it was saved by another configuration."""
        saved = state.get("config") if isinstance(state, dict) else None
        if saved != dataclasses.asdict(self.config):
            raise ValueError(f"the trainee state is for another detector configuration: {saved}")
        try:
            self.restore({**state, "replay": _Replay.from_state(state["replay"])})
        except (KeyError, TypeError, RuntimeError) as exc:
            raise ValueError(f"malformed trainee state: {exc!r}") from None

    def prepare(self, views: np.ndarray) -> None:
        """Register the views and, in cached mode, compute every feature the episode will use.

        One batched backbone pass covers each view and its ``copies - 1`` augmented copies:
        several times cheaper than computing copies view by view on first use (per-call
        overhead dominates batches of a few 128 px images), and most strategies visit most
        views. Each view's copies come from a generator seeded by the episode seed and the
        view index, so they do not depend on the order of anything else.
        """
        if views.ndim != 4 or views.shape[-1] != 3 or views.dtype != np.uint8:
            raise ValueError(f"views must be (N, H, W, 3) uint8, got {views.shape} {views.dtype}")
        self._views = views
        self._prior_boxes = None
        if not self.cached:
            return
        n, k, aug = views.shape[0], self.config.copies, self.config.augment
        matrices = np.empty((n, k, 2, 3))
        images = np.empty((n, k, *views.shape[1:]), dtype=np.uint8)
        for v in range(n):
            rng = np.random.default_rng((self._seed, v))
            matrices[v, 0], images[v, 0] = IDENTITY, views[v]
            for c in range(1, k):
                matrices[v, c] = random_affine(rng, aug, views.shape[1:3])
                images[v, c] = colour_jitter(apply_affine(views[v], matrices[v, c]), rng, aug)
        with torch.no_grad():
            feats = channels_last(self.backbone(to_tensor(images.reshape(n * k, *views.shape[1:]))))
        self._copy_features = feats.view(n, k, *feats.shape[1:])
        self._features = self._copy_features[:, 0].contiguous()
        self._matrices = matrices
        if self.size_prior is not None:  # frozen, on frozen features: once per episode
            with torch.no_grad():
                self._prior_boxes = self.size_prior(self._features)

    def _event(self, view: View, box: np.ndarray | None) -> _Event:
        """The inputs and per-copy labels of a training event on ``view`` labelled ``box``."""
        k, aug = self.config.copies, self.config.augment
        if isinstance(view, int | np.integer):
            image = self._prepared(int(view))
            if self.cached:
                feats, matrices = self._copy_features[int(view)], self._matrices[int(view)]
                moved = [
                    transform_box(box, m, image.shape[:2], aug.min_box_fraction) for m in matrices
                ]
                residual = None if box is None else self._size_residual([int(view)], feats[:1], box)
                return _Event(feats, [_as_rows(b) for b in moved], residual)
        else:
            image = _check_view(view)
        images, moved = augment_batch(image, box, k, self._rng, aug)
        inputs = to_tensor(images)
        residual = None
        with torch.no_grad():
            if self.cached:
                inputs = channels_last(self.backbone(inputs))
            if box is not None:  # the view itself is copy 0
                first = inputs[:1] if self.cached else channels_last(self.backbone(inputs[:1]))
                residual = self._size_residual([view], first, box)
        return _Event(inputs, [_as_rows(b) for b in moved], residual)

    @torch.no_grad()
    def _size_residual(
        self, items: list[View], features: torch.Tensor, box: np.ndarray
    ) -> np.ndarray:
        """The label's log size minus the base sizes at its centre cell (``_Event``)."""
        base = self._base_sizes(items, features)[0]  # (h, w, 4)
        ix, iy = centre_cell(box, tuple(base.shape[:2]))
        target = np.log(np.maximum(np.asarray(box[2:]) - np.asarray(box[:2]), 1.0) / STRIDE)
        return target - base[iy, ix, :2].double().numpy()

    def training_round(self, view: View, box: np.ndarray | None) -> float:
        image = self._prepared(int(view)) if isinstance(view, int | np.integer) else view
        if box is not None:
            box = validate_box(box, image.shape[1], image.shape[0])
        event = self._event(view, box)
        events = [event]
        if self.config.replay_per_round and self._replay:
            # One copy of each replayed event: enough to remember it, at a fraction of the cost.
            remembered = self._replay.events()
            n = min(len(remembered), self.config.replay_per_round)
            for i in self._rng.choice(len(remembered), n, replace=False):
                past = remembered[int(i)]
                c = int(self._rng.integers(len(past.boxes)))
                events.append(_Event(past.inputs[c : c + 1], past.boxes[c : c + 1]))
        self._replay.add(view, event)
        inputs = torch.cat([e.inputs for e in events])
        heat_t, reg_t, mask_t = make_targets(
            [b for e in events for b in e.boxes],
            (image.shape[0] // STRIDE, image.shape[1] // STRIDE),
        )
        learn_sizes = self._sizes_learnt()
        losses = []
        for _ in range(self.config.steps_per_round):
            if self.cached:  # the head alone: closed-form gradients, no autograd graph
                losses.append(loss_and_grads(self.head, inputs, heat_t, reg_t, mask_t))
            else:
                heat, reg = self.head(channels_last(self.backbone(inputs)))
                loss = focal_loss(heat, heat_t) + box_loss(reg, reg_t, mask_t)
                self._optimizer.zero_grad(set_to_none=True)
                loss.backward()
                losses.append(float(loss.detach()))
            self._step(learn_sizes)
        return float(np.mean(losses))

    def _sizes_learnt(self) -> bool:
        """Whether the replay holds boxes on enough views (``box_views``) for online rounds to
        train the box branch, and detection to use it."""
        views = self.config.box_views
        return views is not None and self._replay.boxed_views() >= views

    def _step(self, learn_sizes: bool) -> None:
        """One Adam step; without ``learn_sizes`` the box branch keeps its weights (until the
        replay holds boxes on ``box_views`` views), and the hidden layer keeps its weights and
        its Adam state (no gradient: the step skips it) until ``probe_steps`` steps have been
        taken with a box in the replay."""
        if self._boxed_steps < self.config.probe_steps:
            self.head.hidden.weight.grad = self.head.hidden.bias.grad = None
        if self._replay.boxed_views():
            self._boxed_steps += 1
        if learn_sizes:
            self._optimizer.step()
            return
        box = self.head.branch(box=True)
        before = [p.clone() for p in box]
        self._optimizer.step()
        for p, old in zip(box, before, strict=True):
            p.copy_(old)

    def detect(
        self, views: Sequence[View] | np.ndarray, threshold: float = 0.0
    ) -> list[Detections]:
        items: list[View] = list(views)
        if not items:
            return []
        with torch.inference_mode():
            features = self._view_features(items)
            heat, reg = self.head(features)
            if not self._sizes_learnt():
                reg = self._base_sizes(items, features, reg)
                if self.config.size_from_label:
                    offset = self._replay.size_offset(self.config.size_tolerance)
                    offset = torch.from_numpy(offset).to(reg.dtype)
                    reg = reg.clone()
                    reg[..., :2] += offset
            decoded = decode(heat, reg, self.config.top_k, threshold)
        return [Detections(b, s) for b, s in decoded]

    def _base_sizes(
        self, items: list[View], features: torch.Tensor, reg: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The sizes drawn while the box branch is held: the size prior on ``features`` of
        ``items`` (from the episode's cache where it can), else the head's own box branch
        (``reg``, computed here if not given)."""
        if self.size_prior is None:
            return self.head(features)[1] if reg is None else reg
        cache = self._prior_boxes
        if cache is not None and all(isinstance(v, int | np.integer) for v in items):
            idx = [int(v) for v in items]
            return cache if idx == list(range(len(cache))) else cache[idx]
        return self.size_prior(features)

    def _view_features(self, items: list[View]) -> torch.Tensor:
        """Channels-last backbone features of views, from the cache where they are there."""
        if all(isinstance(v, int | np.integer) for v in items):
            idx = [int(v) for v in items]
            for i in idx:
                self._prepared(i)
            if self.cached:
                assert self._features is not None
                if idx == list(range(len(self._features))):  # AP over the space: no gather
                    return self._features
                return self._features[idx]
            assert self._views is not None
            return channels_last(self.backbone(to_tensor(self._views[idx])))
        images = np.stack(
            [
                self._prepared(int(v)) if isinstance(v, int | np.integer) else _check_view(v)
                for v in items
            ]
        )
        return channels_last(self.backbone(to_tensor(images)))

    def _prepared(self, index: int) -> np.ndarray:
        if self._views is None:
            raise RuntimeError(
                "no views prepared: call prepare(views) before naming views by index"
            )
        if not 0 <= index < self._views.shape[0]:
            raise IndexError(f"view {index} not in the {self._views.shape[0]} prepared views")
        return self._views[index]


def _as_rows(box: np.ndarray | None) -> np.ndarray:
    return np.zeros((0, 4)) if box is None else np.asarray(box, dtype=np.float64).reshape(1, 4)


def _check_view(view: np.ndarray) -> np.ndarray:
    if not isinstance(view, np.ndarray) or view.ndim != 3 or view.shape[-1] != 3:
        raise ValueError(
            f"a view must be an (H, W, 3) uint8 image, got {getattr(view, 'shape', view)}"
        )
    if view.dtype != np.uint8:
        raise ValueError(f"a view must be uint8, got {view.dtype}")
    return view
