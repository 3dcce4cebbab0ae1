"""The size prior: the base model's box sizes, read from a cell and its neighbours.

Why it exists: until the replay holds boxes on ``CenterNetConfig.box_views`` views, online
training keeps the box sizes of the base model (a box branch trained on one or two labelled
views fits those views and comes out wrong where the subject turns). With few labels, most
views the trainee then missed had a detection centred on the subject at an IoU of 0.3-0.5 with
the truth: found, but drawn the wrong size. The head's own box branch reads one cell's 64
features through 16 hidden units. On 40 held-out procedural scenes its boxes at the subjects'
centre cells have a mean IoU of 0.74 with the truth, and 9.7% of them are below 0.5. A
regressor of the cell's 3x3 neighbourhood through two hidden layers of 128 units, fitted on
the frozen backbone's features of 600 more scenes, gets 0.80 and 5%: a subject is 2-6 cells
wide, so its extent shows in the cells around its centre more than in the centre alone.

The prior is frozen: no online round trains it. Its inputs are the frozen backbone's features,
so the fast detector computes it once per episode for every view, and it costs nothing per AP
evaluation. Its output has the head's box encoding (log width and log height in cells, centre
offset within the cell), so it can stand in for the box branch in :func:`centernet.decode`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (torch's convention)
from torch import nn
from tqdm import tqdm

from trainee.backbone import FEATURES, STRIDE, Backbone
from trainee.centernet import channels_last, make_targets, to_tensor
from trainee.pretrain import cosine_schedule

log = logging.getLogger(__name__)

NEIGHBOURHOOD = 3
"""Side of the square of cells, centred on the cell, whose features the prior reads."""


@dataclass(frozen=True)
class SizePriorConfig:
    """Fitting the size prior on a frozen backbone."""

    hidden: int = 128
    """Units in each of the two hidden layers."""
    steps: int = 6000
    """Adam steps over the gathered object centres."""
    batch_size: int = 512
    """Object centres per step."""
    lr: float = 1e-3
    """Peak learning rate (cosine decay to 5% of it)."""
    seed: int = 0
    """Seeds initialisation and sampling."""

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.steps < 1 or self.batch_size < 1:
            raise ValueError("hidden, steps and batch_size must be >= 1")
        if not self.lr > 0.0:
            raise ValueError(f"lr must be > 0, got {self.lr}")


def neighbourhoods(features: torch.Tensor) -> torch.Tensor:
    """Channels-last (B, h, w, C) -> (B, h, w, 9C): each cell's 3x3 neighbourhood, zero-padded
    at the border (channel-major: index ``c * 9 + k`` for channel c at position k)."""
    b, h, w, c = features.shape
    grid = features.permute(0, 3, 1, 2)
    k = NEIGHBOURHOOD
    cols = F.unfold(grid, k, padding=k // 2)  # (B, C*k*k, h*w)
    return cols.view(b, c * k * k, h, w).permute(0, 2, 3, 1)


class SizePrior(nn.Module):
    """Channels-last features (B, h, w, C) -> per-cell box regression (B, h, w, 4)."""

    def __init__(self, hidden: int = SizePriorConfig.hidden) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Linear(FEATURES * NEIGHBOURHOOD**2, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 4),
        )

    @property
    def hidden(self) -> int:
        return int(self.layers[0].out_features)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.layers(neighbourhoods(features))


@torch.no_grad()
def centre_samples(
    backbone: Backbone, images: np.ndarray, boxes: list[np.ndarray]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The prior's training pairs from labelled views: at each object's centre cell, that cell's
    neighbourhood features (n, 9C) and its box target (n, 4), as ``make_targets`` encodes it."""
    grid = (images.shape[1] // STRIDE, images.shape[2] // STRIDE)
    inputs = neighbourhoods(channels_last(backbone(to_tensor(images))))
    _, reg, mask = make_targets(boxes, grid)
    at = mask[..., 0] > 0
    return inputs[at], reg[at]


def fit_size_prior(
    inputs: torch.Tensor, targets: torch.Tensor, config: SizePriorConfig
) -> tuple[SizePrior, dict]:
    """Fit a prior to ``centre_samples`` pairs by L1, the head's box loss; returns it and a
    summary (the mean L1 per target before and after, over all pairs)."""
    if len(inputs) == 0 or len(inputs) != len(targets):
        raise ValueError(f"need matching, non-empty samples, got {len(inputs)} and {len(targets)}")
    torch.manual_seed(config.seed)
    prior = SizePrior(config.hidden)
    generator = torch.Generator().manual_seed(config.seed)
    optimizer = torch.optim.Adam(prior.parameters(), lr=config.lr)
    schedule = cosine_schedule(optimizer, config.steps)
    before = _mean_l1(prior, inputs, targets)
    for _step in tqdm(range(config.steps), desc="size prior", unit="step", mininterval=2.0):
        idx = torch.randint(len(inputs), (config.batch_size,), generator=generator)
        loss = (prior.layers(inputs[idx]) - targets[idx]).abs().sum(1).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
    prior.eval()
    summary = {
        "samples": len(inputs),
        "steps": config.steps,
        "hidden": config.hidden,
        "l1_before": round(before, 4),
        "l1_after": round(_mean_l1(prior, inputs, targets), 4),
    }
    log.info("size prior fitted: %s", summary)
    return prior, summary


@torch.no_grad()
def _mean_l1(prior: SizePrior, inputs: torch.Tensor, targets: torch.Tensor) -> float:
    total = sum(
        float((prior.layers(inputs[i : i + 8192]) - targets[i : i + 8192]).abs().sum())
        for i in range(0, len(inputs), 8192)
    )
    return total / (len(inputs) * 4)
