"""Checkpoints of the curiosity agent: written atomically, read without unpickling code.

A checkpoint is a plain dict saved with ``torch.save`` and read with ``torch.load(...,
weights_only=True)``, so it holds only tensors, dicts, lists, tuples, numbers, strings and
None: a file from elsewhere can carry no code. Random-number states are stored as such values
(numpy's as its state dict, Python's as a tuple, torch's as a uint8 tensor).

Keys: ``format``, ``lstm_hidden`` and ``network`` (all a policy needs), plus for resuming
training ``target``, ``optimizer``, ``counters``, ``rng``, ``config`` and ``replay_token``
(which must match the replay file beside the checkpoint), and ``averaged``: the weight
averages by decay (``agent.weight_average``; absent from files made before them).
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agent.dqn import CONV_FEATURES, QNetwork
from orbit.durable import replacing

FORMAT = "curiosity-dqn/1"
POLICY_KEYS = ("format", "lstm_hidden", "network")
TRAINING_KEYS = (*POLICY_KEYS, "target", "optimizer", "counters", "rng", "config", "replay_token")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file."""


def save_checkpoint(state: dict[str, Any], path: Path) -> None:
    """``torch.save`` to a temporary file, then rename: a crash never leaves half a file."""
    with replacing(Path(path)) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path, require: tuple[str, ...] = POLICY_KEYS) -> dict[str, Any]:
    """Read and check a checkpoint; raises CheckpointError naming ``path`` if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a bad file: name it, keep the cause
        raise CheckpointError(f"{path}: not a readable curiosity checkpoint ({exc})") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(
            f"{path}: not a curiosity checkpoint (format {found!r}, expected {FORMAT!r})"
        )
    missing = [k for k in require if k not in state]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {', '.join(missing)}")
    if not isinstance(state["lstm_hidden"], int) or state["lstm_hidden"] < 1:
        raise CheckpointError(f"{path}: bad lstm_hidden {state['lstm_hidden']!r}")
    network = state["network"]
    if not isinstance(network, dict) or not all(
        isinstance(v, torch.Tensor) for v in network.values()
    ):
        raise CheckpointError(f"{path}: 'network' is not a dict of tensors")
    return state


def network_from_checkpoint(state: dict[str, Any], path: Path, key: str = "network") -> QNetwork:
    """The Q-network stored under ``key``, in evaluation mode; CheckpointError if it does not
    fit the architecture."""
    weights = state[key].get("lstm.weight_ih_l0")
    # The LSTM's input width tells the inputs: the conv features, the position, maybe the time,
    # then the coverage, then the trainee's two, then the asked views' distance.
    extra = 0 if weights is None else weights.shape[-1] - CONV_FEATURES - 1
    net = QNetwork(
        state["lstm_hidden"],
        time_input=extra >= 1,
        coverage_input=extra >= 2,
        trainee_input=extra >= 4,
        asked_input=extra >= 5,
    )
    try:
        net.load_state_dict(state[key])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: {key!r} does not fit the Q-network ({exc})") from exc
    return net.eval()


def weights_copy(network: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The network's state dict, detached and cloned: it stays as it is while training goes on."""
    return {k: v.detach().clone() for k, v in network.state_dict().items()}


def policy_state(network: QNetwork) -> dict[str, Any]:
    """A policy file's content (``POLICY_KEYS``): what ``curiosity export`` writes."""
    return {"format": FORMAT, "lstm_hidden": network.lstm_hidden, "network": weights_copy(network)}


def average_key(decay: float) -> str:
    """How a decay is named in checkpoints, snapshot files and ``curiosity export --average``."""
    return f"{decay:g}"


def export_policy(checkpoint: Path, out: Path, average: float | None = None) -> Path:
    """Write only what a policy needs (``POLICY_KEYS``) from a training checkpoint: a file a
    quarter the size, which is what ships as the package's agent. ``average``: export the
    weight average of that decay (``agent.weight_average``) in place of the network."""
    state = load_checkpoint(Path(checkpoint))
    if average is not None:
        averaged = state.get("averaged") or {}
        key = average_key(average)
        if key not in averaged:
            kept = ", ".join(averaged) or "none"
            raise CheckpointError(f"{checkpoint}: no weight average {key} (it keeps: {kept})")
        state = {**state, "network": averaged[key]}
    network_from_checkpoint(state, Path(checkpoint))  # refuse a network that does not fit
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint({k: state[k] for k in POLICY_KEYS}, Path(out))
    return Path(out)


# -- random-number states ------------------------------------------------------------------
def rng_state(np_rng: np.random.Generator) -> dict[str, Any]:
    """Every random stream training draws from, as weights_only-loadable values."""
    return {
        "numpy": np_rng.bit_generator.state,
        "python": random.getstate(),
        "torch": torch.get_rng_state(),
    }


def restore_rng(state: dict[str, Any], np_rng: np.random.Generator) -> None:
    """Put every stream back where :func:`rng_state` found it."""
    np_rng.bit_generator.state = state["numpy"]
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    torch.set_rng_state(state["torch"])


__all__ = [
    "FORMAT",
    "CheckpointError",
    "average_key",
    "export_policy",
    "load_checkpoint",
    "network_from_checkpoint",
    "policy_state",
    "restore_rng",
    "rng_state",
    "save_checkpoint",
    "weights_copy",
]
