"""The online head's loss and gradients in closed form, without autograd.

A training round of the fast trainee is two Adam steps of a two-layer head on a few thousand
cached feature cells. At that size the work is dominated by per-operation overhead, and
autograd's graph bookkeeping was half of it. The head is small enough to differentiate by
hand: this module computes exactly the loss of ``focal_loss + box_loss`` and writes the
gradients into ``.grad``, so any torch optimiser can take the step. ``tests/test_head_grad.py``
checks it against autograd.
"""

from __future__ import annotations

import torch

from trainee.centernet import HEAD_HIDDEN, Head

EPS = 1e-4
"""Probability clamp of the focal loss (as in ``centernet.focal_loss``)."""


@torch.no_grad()
def loss_and_grads(
    head: Head,
    features: torch.Tensor,
    heat_t: torch.Tensor,
    reg_t: torch.Tensor,
    mask_t: torch.Tensor,
) -> float:
    """``focal_loss + box_loss`` of ``head`` on channels-last ``features``; sets ``.grad``.

    Shapes: features (..., C); heat_t and mask_t (..., 1); reg_t (..., 4), as produced by
    ``centernet.make_targets``.
    """
    x = features.reshape(-1, features.shape[-1])
    t = heat_t.reshape(-1, 1)
    r_t = reg_t.reshape(-1, 4)
    m = mask_t.reshape(-1, 1)
    w1, b1 = head.hidden.weight, head.hidden.bias
    wh, bh = head.heatmap.weight, head.heatmap.bias
    wb, bb = head.box.weight, head.box.bias

    z = torch.addmm(b1, x, w1.t())
    h = z.clamp_min(0.0)
    h_heat, h_box = h[:, :HEAD_HIDDEN], h[:, HEAD_HIDDEN:]
    logit = torch.addmm(bh, h_heat, wh.t())
    reg = torch.addmm(bb, h_box, wb.t())

    # Focal loss: -(1-p)^2 log p at centres, -(1-t)^4 p^2 log(1-p) elsewhere, over n_pos.
    s = torch.sigmoid(logit)
    p = s.clamp(EPS, 1 - EPS)
    inside = (s > EPS) & (s < 1 - EPS)  # the clamp's gradient is zero outside
    pos = t.eq(1.0)
    n_pos = pos.sum().clamp(min=1).to(x.dtype)
    log_p, log_q = torch.log(p), torch.log1p(-p)
    neg_w = (1 - t) ** 4
    q = 1 - p
    focal = torch.where(pos, -log_p * q * q, -log_q * p * p * neg_w).sum() / n_pos
    # d/dlogit, through dp/dlogit = p (1 - p).
    d_pos = q * q * (2 * p * log_p - q)
    d_neg = neg_w * p * p * (p - 2 * q * log_q)
    d_logit = torch.where(pos, d_pos, d_neg) * inside / n_pos

    # Box loss: L1 at object centres, over the number of centres.
    n_box = m.sum().clamp(min=1.0)
    diff = reg - r_t
    box = (diff.abs() * m).sum() / n_box
    d_reg = torch.sign(diff) * m / n_box

    d_h = torch.cat([d_logit @ wh, d_reg @ wb], dim=1) * (z > 0)
    head.heatmap.weight.grad = d_logit.t() @ h_heat
    head.heatmap.bias.grad = d_logit.sum(0)
    head.box.weight.grad = d_reg.t() @ h_box
    head.box.bias.grad = d_reg.sum(0)
    head.hidden.weight.grad = d_h.t() @ x
    head.hidden.bias.grad = d_h.sum(0)
    return float(focal + box)
