"""Detectors by name, for configs and command lines: ``fast``, ``naive`` and ``ssd300``."""

from __future__ import annotations

from trainee.detector import Detector

DETECTORS = ("fast", "naive", "ssd300")


def make_detector(name: str, weights: str | None = None) -> Detector:
    """A fresh detector; ``weights`` overrides the default base weights (a file path)."""
    if name in ("fast", "naive"):
        from trainee.fast import CenterNetConfig, CenterNetDetector

        mode = "cached" if name == "fast" else "full"
        return CenterNetDetector(CenterNetConfig(mode=mode, weights=weights or "builtin"))
    if name == "ssd300":
        from trainee.ssd import SSDConfig, SSDDetector

        return SSDDetector(SSDConfig(weights=weights))
    raise ValueError(f"unknown detector {name!r}; choose from {DETECTORS}")
