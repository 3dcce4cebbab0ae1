"""The curiosity agent's deep recurrent Q-network and the maths of learning it (paper, 4.3).

The network is Hausknecht & Stone's DRQN with the paper's additions: the drone's position is
concatenated to the convolutional features (Figure 3), and the head is dueling (Wang et al.).
Learning is double Q (van Hasselt et al.) on sequences sampled from replay, with the loss only
on the latter half of each sequence (Lample & Chaplot): the first half replays the agent's
recent past through the LSTM so that its state is meaningful when the loss starts, because a
sequence drawn from the middle of an episode would begin from a zero state the agent never
had. With stored states (R2D2) it begins from the state the acting network had there, possibly
stale by a few thousand updates, which the burn-in then refreshes.

Shapes: B sequences of T steps; images (B, T, 84, 84, 5) uint8 as the environment emits them
(or already :func:`scaled`, (B, T, 5, 84, 84) float),
positions (B, T, 1) float in [0, 1), Q values (B, T, 4).

**Time input** (not in the paper; ``time_input=True``): the share of the time budget already
spent, (B, T, 1) in [0, 1], is concatenated beside the position. An episode ends at the budget,
so the value of moving on to label another view depends on how much time is left to train on
it: without the time, the state is not Markov for a finite-horizon task (Pardo et al., "Time
Limits in Reinforcement Learning", 2018), and the LSTM would have to count up to 100 steps
from sequences of 16.

**Coverage input** (not in the paper; ``coverage_input=True``, which needs the time input): the
ring distance from the current view to the nearest view trained with a box, as a share of half
the orbit, (B, T, 1) in [0, 1], concatenated after the time. A second label is worth most far
from the first, and where the first went is history the image does not show.

**Trainee input** (not in the paper; ``trainee_input=True``, which needs the coverage input):
two scalars after the coverage, both in [0, 1]: the detector's best confidence at the current
view, and the age of the current track as a share of the tracker's ``max_updates`` (1 where
nothing is tracked). The image draws detections by confidence, but a policy that must judge
when a view has been learnt, or when its track is about to end, reads these more directly;
and the track's age is not in the image at all.

**Asked input** (not in the paper; ``asked_input=True``, which needs the trainee input): the
ring distance from the current view to the nearest view already asked, any answer, as the
coverage measures it, after the trainee's two. Where an ask was answered "not visible" the
coverage stays at 1 but this is 0: without it a network cannot tell a view it asked in vain
from one never asked, and second stages learnt to ask there, step aside, come back and ask
again for a whole episode (docs/experiments/2026-12-20-run-w1-and-props.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 (the conventional name)
from torch import nn

N_ACTIONS = 4
IMAGE_SHAPE = (84, 84, 5)
CONV_FEATURES = 512
"""Channels of the last convolution, whose output is 1x1: the image's feature vector."""

SCALAR_INPUTS = ("time", "coverage", "confidence", "track_age", "asked")
"""The optional scalar inputs, by the keyword :meth:`QNetwork.forward` takes them and the key
observations and replay batches carry them under, in the order the LSTM reads them."""
LSTMState = tuple[torch.Tensor, torch.Tensor]
"""(h, c), each (1, B, lstm_hidden): PyTorch's layout for a one-layer LSTM."""


class QNetwork(nn.Module):
    """Conv features + position -> LSTM -> dueling Q values (see the module docstring)."""

    def __init__(
        self,
        lstm_hidden: int = 256,
        time_input: bool = False,
        coverage_input: bool = False,
        trainee_input: bool = False,
        asked_input: bool = False,
    ) -> None:
        super().__init__()
        # The LSTM's input width is what tells a stored network's inputs (agent.checkpoint).
        if coverage_input and not time_input:
            raise ValueError("the coverage input comes after the time input: set both")
        if trainee_input and not coverage_input:
            raise ValueError("the trainee input comes after the coverage input: set both")
        if asked_input and not trainee_input:
            raise ValueError("the asked input comes after the trainee input: set both")
        self.lstm_hidden = lstm_hidden
        self.time_input = time_input
        self.coverage_input = coverage_input
        self.trainee_input = trainee_input
        self.asked_input = asked_input
        # 84 -> 20 -> 9 -> 7 -> 1: the 7x7 last kernel sees the whole 7x7 map (paper, Fig. 3).
        # ReLUs in place: no convolution's output is needed after its ReLU, and writing them
        # into fresh buffers made an update 4% slower on a quiet machine (one thread), 12%
        # on a busy one.
        self.conv = nn.Sequential(
            nn.Conv2d(IMAGE_SHAPE[2], 32, kernel_size=8, stride=4),
            nn.ReLU(inplace=True),
            nn.Conv2d(32, 64, kernel_size=4, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(64, 64, kernel_size=3, stride=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(64, CONV_FEATURES, kernel_size=7, stride=1),
            nn.ReLU(inplace=True),
        )
        self.lstm = nn.LSTM(self.input_width(), lstm_hidden, batch_first=True)
        self.value = nn.Linear(lstm_hidden, 1)
        self.advantage = nn.Linear(lstm_hidden, N_ACTIONS)

    def input_width(self) -> int:
        """The LSTM's input: the conv features, the position and the scalars read."""
        scalars = int(self.time_input) + int(self.coverage_input) + 2 * int(self.trainee_input)
        return CONV_FEATURES + 1 + scalars + int(self.asked_input)

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """(N, 84, 84, 5) uint8, or :func:`scaled` images -> (N, 512) float conv output.

        The last convolution's 7x7 kernel covers its whole 7x7 input, so it is a matrix
        product, and is computed as one: oneDNN's backward of that convolution took 5.8x as
        long as the product's on this project's CPU (0.198 s against 0.034 s per update's
        272 images, one thread), most of an update's time. The weights stay a convolution's,
        so checkpoints load unchanged, and ``self.conv`` run whole gives the same features.
        """
        x = scaled(image) if image.dtype == torch.uint8 else image
        x = self.conv[:-2](x)
        last, relu = self.conv[-2], self.conv[-1]
        return relu(F.linear(x.flatten(1), last.weight.flatten(1), last.bias))

    def forward(
        self,
        image: torch.Tensor,
        position: torch.Tensor,
        state: LSTMState | None = None,
        time: torch.Tensor | None = None,
        coverage: torch.Tensor | None = None,
        confidence: torch.Tensor | None = None,
        track_age: torch.Tensor | None = None,
        asked: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, LSTMState]:
        """Q values of every step and the LSTM state after the last one.

        ``image`` (B, T, 84, 84, 5) uint8 (or :func:`scaled`), ``position`` (B, T, 1) float,
        ``state`` (h, c) each (1, B, lstm_hidden) or None for zeros (an episode's start),
        ``time`` (B, T, 1) the budget share spent (read only by a network with
        ``time_input``, which requires it), ``coverage`` (B, T, 1) likewise for
        ``coverage_input``, and ``confidence`` and ``track_age`` for ``trainee_input``, and
        ``asked`` for ``asked_input``.
        Returns q (B, T, 4) and the new state, which a caller acting step by step passes back.
        """
        b, t = image.shape[:2]
        feats = self.features(image.flatten(0, 1)).reshape(b, t, CONV_FEATURES)
        scalars = [position.reshape(b, t, 1).to(feats.dtype)]
        for name, value, read in (
            ("time", time, self.time_input),
            ("coverage", coverage, self.coverage_input),
            ("confidence", confidence, self.trainee_input),
            ("track_age", track_age, self.trainee_input),
            ("asked", asked, self.asked_input),
        ):
            if read:
                if value is None:
                    raise ValueError(f"this network reads the {name} input: pass {name}=")
                scalars.append(value.reshape(b, t, 1).to(feats.dtype))
        x = torch.cat([feats, *scalars], dim=2)
        out, new_state = self.lstm(x, state)
        value, advantage = self.value(out), self.advantage(out)
        # Removing the mean advantage makes V and A identifiable (Wang et al., Eq. 9).
        q = value + advantage - advantage.mean(dim=2, keepdim=True)
        return q, new_state


def scaled(image: torch.Tensor) -> torch.Tensor:
    """(..., 84, 84, 5) uint8 -> (..., 5, 84, 84) float in [0, 1]: what the convolutions read.

    HWC -> CHW as a view: the result is channels_last in memory, which oneDNN prefers. A
    caller that runs two networks on the same images (:func:`td_loss`) scales them once.
    """
    return image.movedim(-1, -3).float().div_(255.0)


STAY = 0


def allowed_actions(image: torch.Tensor) -> torch.Tensor:
    """(..., A) bool: the actions that do something in each state image (..., 84, 84, 5).

    A stay with no tracked box (channel 3 empty) changes nothing and costs no time. Left
    selectable, it is a trap for a value learner: while every value is still negative (asking
    costs), the no-op's discounted ``gamma max Q`` beats them all and the greedy agent idles
    until the step cap. So it is masked wherever the state shows no track, when acting and in
    the targets alike.
    """
    tracked = image[..., 3].flatten(-2).amax(dim=-1) > 0
    allowed = torch.ones((*tracked.shape, N_ACTIONS), dtype=torch.bool, device=image.device)
    allowed[..., STAY] = tracked
    return allowed


def masked(q: torch.Tensor, allowed: torch.Tensor) -> torch.Tensor:
    """Q values with disallowed actions at -inf, so argmax and max never pick them."""
    return q.masked_fill(~allowed, float("-inf"))


def double_q_targets(
    q_online_next: torch.Tensor,
    q_target_next: torch.Tensor,
    rewards: torch.Tensor,
    dones: torch.Tensor,
    gamma: float,
    allowed_next: torch.Tensor | None = None,
) -> torch.Tensor:
    """Double-Q targets r + gamma (1 - done) Q_target(s', argmax_a Q_online(s', a)).

    The online network picks the next action and the target network values it, which removes
    the max operator's upward bias. ``q_*_next`` (..., A); ``rewards`` and ``dones`` (...).
    ``dones`` is termination only: a truncated episode still bootstraps. No gradient flows.
    ``allowed_next`` (..., A) restricts the argmax to the actions the next state allows.
    """
    with torch.no_grad():
        chooser = q_online_next if allowed_next is None else masked(q_online_next, allowed_next)
        best = chooser.argmax(dim=-1, keepdim=True)
        next_value = q_target_next.gather(-1, best).squeeze(-1)
        return rewards + gamma * (1.0 - dones.to(rewards.dtype)) * next_value


def latter_half_mask(seq_len: int, batch: int) -> torch.Tensor:
    """(batch, seq_len) float mask: 0 on the first ``seq_len // 2`` steps (burn-in), 1 after."""
    mask = torch.zeros(batch, seq_len)
    mask[:, seq_len // 2 :] = 1.0
    return mask


def sequence_loss(
    q: torch.Tensor,
    actions: torch.Tensor,
    targets: torch.Tensor,
    valid: torch.Tensor,
    exact_start: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean Huber loss of Q(s, a) against ``targets`` over the trained steps.

    ``q`` (B, T, A) with gradient, ``actions`` (B, T) int, ``targets`` (B, T), ``valid`` (B, T)
    (0 on padding past an episode's end). Trained steps are the latter half of each sequence,
    and all steps of a sequence with ``exact_start`` (B,) true: one that begins at its episode's
    first step starts from the true (zero) LSTM state and needs no burn-in; without this the
    first ``T // 2`` steps of every episode, where the agent makes its first request, would
    never be trained.
    """
    mask = trained_steps(valid, exact_start)
    q_taken = q.gather(2, actions.long().unsqueeze(2)).squeeze(2)
    losses = F.smooth_l1_loss(q_taken, targets, reduction="none")
    return (losses * mask).sum() / mask.sum().clamp(min=1.0)


def trained_steps(valid: torch.Tensor, exact_start: torch.Tensor | None = None) -> torch.Tensor:
    """(B, T) float mask of the steps a sequence's loss covers: the latter half, or all steps
    of a sequence that starts at its episode's first step; never padding."""
    b, t = valid.shape
    mask = latter_half_mask(t, b).to(valid.device)
    if exact_start is not None:
        mask = torch.maximum(mask, exact_start.to(mask.dtype).reshape(b, 1).expand(b, t))
    return mask * valid.to(mask.dtype)


def margin_loss(
    q: torch.Tensor,
    actions: torch.Tensor,
    steps: torch.Tensor,
    allowed: torch.Tensor,
    margin: float,
) -> torch.Tensor:
    """DQfD's large-margin loss (Hester et al. 2018) over the (B, T) ``steps`` mask:
    ``max_a [Q(s, a) + margin (a != a_E)] - Q(s, a_E)``, the maxima over ``allowed`` actions.

    It is zero once the demonstrated action a_E leads every other by ``margin``: TD learning
    alone spreads a rare good sequence's value thinly; this makes the greedy action follow it.
    """
    q_taken = q.gather(2, actions.long().unsqueeze(2)).squeeze(2)
    penalty = torch.full_like(q, margin).scatter_(2, actions.long().unsqueeze(2), 0.0)
    best = masked(q + penalty, allowed).amax(dim=2)
    return ((best - q_taken) * steps).sum() / steps.sum().clamp(min=1.0)


def td_loss(
    online: QNetwork,
    target: QNetwork,
    batch: dict[str, torch.Tensor],
    gamma: float,
    demo_weight: float = 0.0,
    demo_margin: float = 0.8,
) -> torch.Tensor:
    """The loss of one replay batch (see :class:`agent.replay.SequenceReplay.sample`).

    Both networks run once over the T + 1 observations of each sequence, from the stored LSTM
    state where the batch has one (``state_h``, ``state_c``: R2D2) and from zeros otherwise:
    steps 0..T-1 give Q(s_t, a_t), steps 1..T give the next-state values, so the next state's
    LSTM state is the one that followed the sequence's own past, as at acting time. With
    ``demo_weight`` > 0 the :func:`margin_loss` of the demonstrated steps (``batch["demo"]``)
    is added with that weight.
    """
    obs, pos = batch["obs"], batch["position"]
    allowed = allowed_actions(obs)
    state = None
    if "state_h" in batch:
        state = (batch["state_h"].unsqueeze(0), batch["state_c"].unsqueeze(0))
    scalars = {k: batch[k] for k in SCALAR_INPUTS if k in batch}
    images = scaled(obs)  # once for both networks
    q_all, _ = online(images, pos, state, **scalars)
    with torch.no_grad():
        q_target_all, _ = target(images, pos, state, **scalars)
    targets = double_q_targets(
        q_all[:, 1:].detach(),
        q_target_all[:, 1:],
        batch["reward"],
        batch["done"],
        gamma,
        allowed[:, 1:],
    )
    loss = sequence_loss(
        q_all[:, :-1], batch["action"], targets, batch["valid"], batch.get("exact_start")
    )
    if demo_weight > 0.0:
        steps = trained_steps(batch["demo"], batch.get("exact_start"))
        loss = loss + demo_weight * margin_loss(
            q_all[:, :-1], batch["action"], steps, allowed[:, :-1], demo_margin
        )
    return loss


__all__ = [
    "IMAGE_SHAPE",
    "N_ACTIONS",
    "SCALAR_INPUTS",
    "QNetwork",
    "allowed_actions",
    "double_q_targets",
    "latter_half_mask",
    "margin_loss",
    "masked",
    "scaled",
    "sequence_loss",
    "td_loss",
    "trained_steps",
]
