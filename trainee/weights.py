"""The pretrained CenterNet weights: where they live, how they are checked, saved and loaded.

The package ships a small pretrained file (``trainee/weights/centernet.pt``, made by
``curiosity pretrain``) so that every episode starts from the same base model and nothing is
downloaded. Files are loaded with ``weights_only=True``: a checkpoint is data, never code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from trainee.backbone import Backbone
from trainee.size_prior import SizePrior

BUILTIN = Path(__file__).parent / "weights" / "centernet.pt"
TRUNK = Path(__file__).parent / "weights" / "shufflenet_v2_x0_5_coco_rgb01.pth"
"""The real-image trunk ``curiosity pretrain`` starts from (FastestDet's, BSD-3-Clause)."""
FORMAT = "curiosity-centernet-2"
"""2: the real-image ShuffleNet backbone (``trainee/backbone.py``); 1: the render-only one."""


class WeightsError(ValueError):
    """A weights file that cannot be used; the message names the file and the problem."""


def save_centernet(
    backbone: nn.Module,
    head: nn.Module,
    path: Path,
    meta: dict[str, Any],
    size_prior: SizePrior | None = None,
) -> Path:
    """Write the base weights atomically; the size prior is optional (older files lack it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    doc = {"format": FORMAT, "backbone": backbone.state_dict(), "head": head.state_dict()}
    if size_prior is not None:
        doc["size_prior"] = size_prior.state_dict()
    torch.save({**doc, "meta": meta}, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint dictionary, validated as far as its format goes."""
    if not path.is_file():
        hint = " (build it with `curiosity pretrain`)" if path == BUILTIN else ""
        raise WeightsError(f"{path}: weights file not found{hint}")
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise WeightsError(f"{path}: not a readable torch checkpoint ({exc})") from exc
    if not isinstance(doc, dict) or not str(doc.get("format", "")).startswith(
        "curiosity-centernet"
    ):
        raise WeightsError(f"{path}: not a Curiosity CenterNet checkpoint (format {FORMAT!r})")
    if doc["format"] != FORMAT:
        raise WeightsError(
            f"{path}: a {doc['format']!r} weights file, from an older Curiosity; this one reads "
            f"{FORMAT!r} (use the built-in weights, or rebuild it with `curiosity pretrain`)"
        )
    return doc


def load_trunk(backbone: Backbone, path: Path) -> None:
    """Load a real-image ``shufflenet_v2_x0_5`` state dict (``shared/weights`` layout: conv1,
    stage2-4, no conv5 or fc) into the backbone's trunk; WeightsError names the file if it
    cannot."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: backbone weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise WeightsError(f"{path}: not a readable torch state dict ({exc})") from exc
    if not isinstance(state, dict):
        raise WeightsError(f"{path}: not a state dict (got {type(state).__name__})")
    try:
        backbone.trunk.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise WeightsError(
            f"{path}: not shufflenet_v2_x0_5 weights in torchvision's layout ({first})"
        ) from exc


def load_centernet(backbone: nn.Module, head: nn.Module, path: Path | None = None) -> dict:
    """Load weights into ``backbone`` and ``head``; returns the checkpoint's metadata."""
    path = BUILTIN if path is None else Path(path)
    doc = read_checkpoint(path)
    for name, module in (("backbone", backbone), ("head", head)):
        try:
            module.load_state_dict(doc[name])
        except (KeyError, RuntimeError) as exc:
            why = " ".join(str(exc).split())[:200]  # one line: torch's message spans many
            raise WeightsError(
                f"{path}: {name} weights do not fit the network ({why}); use the built-in "
                "weights, or rebuild this file with `curiosity pretrain`"
            ) from exc
    return dict(doc.get("meta", {}))


def load_size_prior(path: Path | None = None) -> SizePrior:
    """The size prior stored beside the base weights; its width is read from the file."""
    path = BUILTIN if path is None else Path(path)
    doc = read_checkpoint(path)
    state = doc.get("size_prior")
    if not isinstance(state, dict):
        raise WeightsError(
            f"{path}: no size prior in this weights file (fit one with `curiosity pretrain "
            "--size-prior-only --out FILE`, or set CenterNetConfig.size_prior=False)"
        )
    try:
        prior = SizePrior(hidden=int(state["layers.0.weight"].shape[0]))
        prior.load_state_dict(state)
    except (KeyError, RuntimeError, AttributeError) as exc:
        raise WeightsError(f"{path}: size prior weights do not fit the network ({exc})") from exc
    return prior.eval()
