"""The trainee's backbone: a real-image ShuffleNetV2 trunk and a small neck to stride-8 features.

Why this trunk: a backbone trained only on the project's flat-shaded renders saw nothing it
knew in a photograph (the base model's P_0 on a real photo ring was 0.001). The trunk is
torchvision's own ``shufflenet_v2_x0_5`` with weights pretrained on real photos (FastestDet's
backbone, BSD-3-Clause; ``trainee/weights/README.md`` says where it came from): 0.35 M
parameters, cheap enough to run on all 30 views of an episode and their augmented copies in
about 0.2 s on two cores at 128 px.

Why the neck: the online head reads one feature cell per box centre, and a 15-50 px subject at
128 px needs cells of 8 px. The trunk's stride-8 stage (stage2, 48 channels) is too shallow to
know what an object is; its deeper stages (stride 16 and 32) know more but are too coarse. The
neck upsamples both to stride 8, concatenates them with stage2 and mixes them into 64 channels,
with one dilated 3x3 layer for context. It is trained in ``curiosity pretrain`` with the trunk
frozen, so the trunk keeps its real-image features, and both stay frozen online.

The trunk's batch norms always run on their stored statistics (``train()`` keeps them in eval
mode): online batches are a handful of copies of one view, far too few to estimate them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 (torch's convention)
from torch import nn

FEATURES = 64
"""Channels of the backbone's output."""
STRIDE = 8
"""Input pixels per feature cell."""
TRUNK_CHANNELS = (48, 96, 192)
"""Channels of shufflenet_v2_x0_5's stage2 (stride 8), stage3 (16) and stage4 (32)."""


def _shufflenet() -> nn.Module:
    import torchvision  # here: it is slow to import and only the backbone needs it

    net = torchvision.models.shufflenet_v2_x0_5(weights=None)
    net.conv5 = nn.Identity()  # not in the real-image files, and not used
    net.fc = nn.Identity()
    return net


def _block(cin: int, cout: int, kernel: int, dilation: int = 1) -> nn.Sequential:
    # GroupNorm, not BatchNorm: the neck runs on single views in flight.
    pad = dilation * (kernel // 2)
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, padding=pad, dilation=dilation, bias=False),
        nn.GroupNorm(8, cout),
        nn.ReLU(inplace=True),
    )


class Backbone(nn.Module):
    """RGB (B, 3, H, W) in [0, 1] -> features (B, 64, H/8, W/8); H and W multiples of 32.

    The input is not normalised by a mean and standard deviation: the real-image weights were
    trained on RGB in [0, 1], and normalising made their features worse (shared/weights).
    """

    def __init__(self) -> None:
        super().__init__()
        self.trunk = _shufflenet()
        self.neck = nn.Sequential(
            _block(sum(TRUNK_CHANNELS), FEATURES, 1),
            _block(FEATURES, FEATURES, 3, dilation=2),
        )

    def train(self, mode: bool = True) -> Backbone:
        super().train(mode)
        self.trunk.eval()  # batch norms on their stored statistics, always (module docstring)
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = self.trunk
        s2 = t.stage2(t.maxpool(t.conv1(x)))
        s3 = t.stage3(s2)
        s4 = t.stage4(s3)
        # The neck's first layer is a 1x1 convolution of [s2, up(s3), up(s4)]. Both it and
        # bilinear upsampling are linear, so each stage is projected to 64 channels first and
        # only the projections are upsampled: the same output, at a quarter of the upsampling.
        mix, norm, relu = self.neck[0]
        w = mix.weight
        a, b = TRUNK_CHANNELS[0], TRUNK_CHANNELS[0] + TRUNK_CHANNELS[1]
        size = s2.shape[-2:]
        y = F.conv2d(s2, w[:, :a])
        for stage, part in ((s3, w[:, a:b]), (s4, w[:, b:])):
            y = y + F.interpolate(F.conv2d(stage, part), size=size, mode="bilinear")
        return self.neck[1](relu(norm(y)))
