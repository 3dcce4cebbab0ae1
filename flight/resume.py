"""Resuming an interrupted flight: ``curiosity fly --resume DIR``.

A flight writes two files into its output directory, each atomically (a crash leaves the old
version or the new one, never half of one):

- ``mission.json`` at the start: the command's options, so that ``--resume DIR`` flies the
  same mission (same orbit, policy, detector, mission id and operator topics) without them
  being typed again; options given with ``--resume`` win, e.g. a new ``--connect``.
- ``resume.pt`` after every step: the trainee's state (weights, optimizer, replay), the view,
  the clock and the label coverage of Algorithm 1's rules, and the flight's counters. A torch
  file of plain tensors and numbers, read back with ``weights_only=True``.

The operator's answers are in ``annotations/`` already (fsynced as they arrive) and are kept:
the resumed flight appends to them. Its recording goes to ``flight-resumed-N.rrd`` beside
``flight.rrd``, with the same recording id, so the viewer shows both parts as one mission.

Not carried over: the tracker's box (the vehicle left the view; the resumed flight starts
untracked, as after a lost track) and the recurrent policy's memory (it starts afresh; the
clock, view and coverage it observes are restored).
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path
from typing import Any

from orbit.durable import write_atomic, write_json_atomic

PROGRESS = "resume.pt"
ARGUMENTS = "mission.json"
FORMAT = "curiosity-flight-progress/1"
SECRET_ARGUMENTS = ("mqtt_password", "operator_secret", "resume", "func", "command")
"""Options never written to mission.json (a password stays in the environment)."""
PATH_ARGUMENTS = ("out", "eval_space")
TUPLE_ARGUMENTS = ("subject", "mqtt", "props")


class ResumeError(ValueError):
    """DIR holds no flight that can be resumed: the message names the file and the problem."""


def save_arguments(out: Path, args: argparse.Namespace) -> None:
    """The flight's options as ``DIR/mission.json``."""
    values = {k: v for k, v in vars(args).items() if k not in SECRET_ARGUMENTS and not callable(v)}
    write_json_atomic(out / ARGUMENTS, {"arguments": values}, indent=2, default=str)


def merge_arguments(args: argparse.Namespace, directory: Path) -> None:
    """Fill the options not given on this command line from ``DIR/mission.json``."""
    path = directory / ARGUMENTS
    try:
        saved = json.loads(path.read_text())["arguments"]
        if not isinstance(saved, dict):
            raise TypeError("arguments is not an object")
    except FileNotFoundError:
        raise ResumeError(f"{path}: not found (not a flight's --out directory?)") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ResumeError(f"{path}: unreadable ({exc})") from None
    for key, value in saved.items():
        if getattr(args, key, None) in (None, False, "") and value is not None:
            if key in PATH_ARGUMENTS:
                value = Path(value)
            elif key in TUPLE_ARGUMENTS:
                value = tuple(value)
            setattr(args, key, value)
    args.out = directory


def save_progress(mission: Any) -> None:
    """``DIR/resume.pt``: everything a resumed flight needs of ``mission`` (a
    flight.mission.Mission) after a step."""
    import torch

    rules = mission.rules
    progress = {
        "format": FORMAT,
        "mission_id": mission.config.mission_id,
        "detector": mission.config.detector,
        "policy": mission.config.policy,
        "steps_done": mission.completed_steps,
        "view": rules.view,
        "time": rules.time,
        "rule_steps": rules.steps,
        "boxed": sorted(rules.boxed),
        "asked": sorted(rules.asked),
        "requests": mission.requests,
        "accepted": mission.accepted,
        "training_rounds": mission.training_rounds,
        "actions": list(mission.actions),
        "ap": list(mission.ap_history),
        "trainee": mission.detector.state(),
    }
    buffer = io.BytesIO()
    torch.save(progress, buffer)
    write_atomic(mission.config.out / PROGRESS, buffer.getvalue())


def load_progress(directory: Path) -> dict[str, Any]:
    """The progress file of an interrupted flight; :class:`ResumeError` names what is wrong."""
    import pickle

    import torch

    path = directory / PROGRESS
    if not path.exists():
        raise ResumeError(f"{path}: not found (the flight ended before its first step)")
    try:
        progress = torch.load(path, weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ResumeError(f"{path}: not a flight progress file ({first})") from None
    if not isinstance(progress, dict) or progress.get("format") != FORMAT:
        found = progress.get("format") if isinstance(progress, dict) else type(progress).__name__
        raise ResumeError(f"{path}: format {found!r}, expected {FORMAT!r}")
    return progress


def apply_progress(mission: Any, progress: dict[str, Any]) -> None:
    """Continue ``mission`` (a flight.mission.Mission, which imports this module) where
    ``progress`` left it (ResumeError on a mismatch)."""
    cfg = mission.config
    path = cfg.out / PROGRESS
    for key in ("mission_id", "detector", "policy"):
        if progress[key] != getattr(cfg, key):
            raise ResumeError(
                f"{path}: saved by a flight with {key} {progress[key]!r}, not {getattr(cfg, key)!r}"
            )
    if progress["steps_done"] >= cfg.steps:
        raise ResumeError(f"{path}: the flight already flew its {cfg.steps} steps")
    if not hasattr(mission.detector, "load_state"):
        raise ResumeError(f"{path}: the {cfg.detector} detector cannot be resumed")
    try:
        mission.detector.load_state(progress["trainee"])
    except ValueError as exc:
        raise ResumeError(f"{path}: {exc}") from None
    rules = mission.rules
    rules.reset(int(progress["view"]))
    rules.time, rules.steps = int(progress["time"]), int(progress["rule_steps"])
    rules.boxed = {int(v) for v in progress["boxed"]}
    # Progress files from before the asked input: every boxed view was asked or tracked.
    rules.asked = {int(v) for v in progress.get("asked", progress["boxed"])}
    mission.completed_steps = mission.resumed_at = int(progress["steps_done"])
    mission.requests, mission.accepted = int(progress["requests"]), int(progress["accepted"])
    mission.training_rounds = int(progress["training_rounds"])
    mission.actions = [str(a) for a in progress["actions"]]
    mission.ap_history = [float(a) for a in progress["ap"]]
    mission.ap = mission.ap_history[-1] if mission.ap_history else None


def recording_name(directory: Path) -> str:
    """``flight.rrd`` for a new flight; ``flight-resumed-N.rrd``, the first free N, after it."""
    if not (directory / "flight.rrd").exists():
        return "flight.rrd"
    n = 1
    while (directory / f"flight-resumed-{n}.rrd").exists():
        n += 1
    return f"flight-resumed-{n}.rrd"
