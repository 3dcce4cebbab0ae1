"""Measure the tracker backends and label checks of :mod:`trainee.tracker` on orbits.

A track starts at a labelled view (the truth box, as an operator would give it) and is followed
view by view around the orbit, 12 degrees a step, in both directions, until it fails or has
made ``--steps`` updates (60: two laps, the poisoning case of a track that never lets go).
Each backend runs once with only the old geometric rules (jump, visibility, size); every box
is recorded with its IoU against the truth (a box on a view without a subject counts as IoU 0)
and the quantities the new checks look at. The checks only end a track early, never change a
box, so each check configuration is applied to the recorded tracks by cutting each track at
its first failing box: exactly what :class:`~trainee.tracker.Tracker` would return. The
default configuration is then re-run for real (``--verify``) to confirm that.

Scenes: rendered orbits (``scenes.scene.render_orbit``; default scenes, far orbits with small
subjects, and cluttered ones with decoys), the real photo ring and the ring padded to drone
scale (``/work/shared/tools/pad_scene.py RING OUT 3.0``).

    .venv/bin/python scripts/measure_trackers.py --seeds 12 --stride 2 \
        --pad-ring /tmp/dino_pad3 > table.md
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trainee import track_checks
from trainee.boxes import iou
from trainee.tracker import Tracker, TrackerConfig

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("CURIOSITY_SHARED", REPO.parent / "shared"))
RING = SHARED / "data" / "rings" / "dino_ring"
FIRST_SEED = 7000  # clear of the evaluation seeds (0-99, 500-529)


@dataclass
class Scene:
    group: str
    views: np.ndarray
    boxes: np.ndarray


def load_scenes(
    seeds: int, pad_ring: Path | None, first_seed: int = FIRST_SEED, surveys: tuple = ()
) -> list[Scene]:
    """Rendered orbits of three kinds, the real ring (and its padded copy) and SITL surveys
    answered with the simulator's truth (``docs/experiments/scripts/answer_with_truth.py``)."""
    from orbit.coco import read_space
    from orbit.geometry import OrbitConfig
    from orbit.space import square_resized
    from scenes.scene import render_orbit
    from scenes.world import SceneConfig

    kinds = {
        "render": SceneConfig(),
        "render far": SceneConfig(orbit=OrbitConfig(distance_m=120.0)),
        "render clutter": SceneConfig(n_obs=(25, 30), decoys=3),
    }
    scenes = []
    for g, (group, config) in enumerate(kinds.items()):
        n = seeds if group == "render" else max(1, seeds // 3)
        for seed in range(first_seed + 1000 * g, first_seed + 1000 * g + n):
            space = render_orbit(config, seed).space
            scenes.append(Scene(group, space.views, space.boxes))
    rings = [("ring", RING)] + ([("ring x3 padded", pad_ring)] if pad_ring else [])
    rings += [("sitl survey", Path(d)) for d in surveys]
    for group, path in rings:
        space = square_resized(read_space(path), 128)
        scenes.append(Scene(group, space.views, space.boxes))
    return scenes


def raw_config(kind: str) -> TrackerConfig:
    """The backend with only the old geometric rules: the new checks switched off."""
    return TrackerConfig(
        kind=kind,
        max_updates=10_000,
        appearance="none",
        max_scale_step=1e9,
        max_scale_total=1e9,
        nano_min_score=0.0,
    )


def follow(config: TrackerConfig, scene: Scene, start: int, step: int, steps: int) -> dict:
    """One track: per returned box its IoU, check quantities and update time."""
    tracker = Tracker(config)
    n = len(scene.views)
    first = scene.views[start]
    tracker.init(first, scene.boxes[start])
    boxes: list[dict] = []
    if not tracker.active:
        return {"boxes": boxes, "end": tracker.failure, "ms": []}
    looks = {
        k: track_checks.describe(first, scene.boxes[start], k) for k in ("hist", "hsv", "patch")
    }
    b0 = prev = np.array(scene.boxes[start], dtype=float)
    ms = []
    for k in range(1, steps + 1):
        view_i = (start + step * k) % n
        view = scene.views[view_i]
        t0 = time.perf_counter()
        box = tracker.update(view)
        ms.append(1000 * (time.perf_counter() - t0))
        if box is None:
            break
        new = tracker._box  # unclipped, as the shape check sees it (measurement only)
        assert new is not None
        truth = scene.boxes[view_i]
        s, a = track_checks.size_of(new)
        sp, ap = track_checks.size_of(prev)
        s0, a0 = track_checks.size_of(b0)
        boxes.append(
            {
                "iou": 0.0 if np.isnan(truth[0]) else iou(box, truth),
                "hist": track_checks.similarity(
                    looks["hist"], track_checks.describe(view, box, "hist")
                ),
                "hsv": track_checks.similarity(
                    looks["hsv"], track_checks.describe(view, box, "hsv")
                ),
                "patch": track_checks.similarity(
                    looks["patch"], track_checks.describe(view, box, "patch")
                ),
                "step": max(track_checks.ratio(s, sp), track_checks.ratio(a, ap)),
                "total": max(track_checks.ratio(s, s0), track_checks.ratio(a, a0)),
                "score": tracker.last_score,
            }
        )
        prev = new.copy()
    return {"boxes": boxes, "end": tracker.failure, "ms": ms}


def collect(kind: str, scenes: list[Scene], stride: int, steps: int) -> list[dict]:
    tracks = []
    for si, scene in enumerate(scenes):
        for start in range(0, len(scene.views), stride):
            if np.isnan(scene.boxes[start][0]):
                continue
            for step in (1, -1):
                track = follow(raw_config(kind), scene, start, step, steps)
                track.update(group=scene.group, scene=si, start=start, dir=step)
                tracks.append(track)
    return tracks


def cut(boxes: list[dict], check: dict) -> list[dict]:
    """The boxes a tracker with ``check`` returns: up to the first failing one."""
    kept = []
    for k, b in enumerate(boxes, start=1):
        if k > check.get("max_updates", 10**9):
            break
        if b["score"] is not None and b["score"] < check.get("min_score", 0.0):
            break
        if b["step"] > check.get("max_scale_step", 1e9) or b["total"] > check.get(
            "max_scale_total", 1e9
        ):
            break
        app = check.get("appearance")
        if app and b[app] < check["min_appearance"]:
            break
        kept.append(b)
    return kept


def summarise(tracks: list[dict], check: dict) -> dict:
    lengths, ious, ms = [], [], []
    for t in tracks:
        kept = cut(t["boxes"], check)
        lengths.append(len(kept))
        ious += [b["iou"] for b in kept]
        ms += t["ms"][: len(kept) + 1]
    late = [b["iou"] for t in tracks for b in cut(t["boxes"], check)[10:]]
    return {
        "tracks": len(tracks),
        "mean": statistics.fmean(lengths) if lengths else 0.0,
        "median": statistics.median(lengths) if lengths else 0.0,
        "good": float(np.mean(np.array(ious) > 0.5)) if ious else float("nan"),
        "bad": float(np.mean(np.array(ious) < 0.3)) if ious else float("nan"),
        "good_per_track": float(np.sum(np.array(ious) > 0.5)) / max(1, len(tracks)),
        "late_boxes": len(late),
        "late_bad": float(np.mean(np.array(late) < 0.3)) if late else float("nan"),
        "ms": float(np.median(ms)) if ms else float("nan"),
    }


def check_cost(scenes: list[Scene], appearance: str) -> float:
    """Milliseconds of one appearance check (describe + similarity) on a 128 px view."""
    view, box = scenes[0].views[0], np.array([30.0, 30.0, 90.0, 80.0])
    ref = track_checks.describe(view, box, appearance)
    t0 = time.perf_counter()
    for _ in range(500):
        track_checks.similarity(ref, track_checks.describe(view, box, appearance))
    return 1000 * (time.perf_counter() - t0) / 500


def standard_checks() -> dict[str, dict]:
    """The defaults, each check taken out of them in turn, and a few alternatives."""
    default = as_check(TrackerConfig())
    no_app = {k: v for k, v in default.items() if k not in ("appearance", "min_appearance")}
    return {
        "none (old rules)": {},
        "defaults": default,
        "defaults, max_updates 10": {**default, "max_updates": 10},
        "defaults, max_updates 60": {**default, "max_updates": 60},
        "defaults without score": {**default, "min_score": 0.0},
        "defaults without appearance": no_app,
        "defaults without shape": {**default, "max_scale_step": 1e9, "max_scale_total": 1e9},
        "defaults, patch 0.5": {**no_app, "appearance": "patch", "min_appearance": 0.5},
        "defaults, hsv 0.4": {**no_app, "appearance": "hsv", "min_appearance": 0.4},
        "hist 0.9 (KCF's best)": {**default, "min_appearance": 0.9},
    }


def table(results: dict, groups: list[str], checks: dict) -> list[str]:
    head = "| backend | checks | scenes | tracks | mean len | median len | IoU>0.5 | IoU<0.3 |"
    lines = [
        head + " good boxes/track | after update 10: boxes, IoU<0.3 | ms/update |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for kind, tracks in results.items():
        for name, check in checks.items():
            for group in groups:
                sel = [t for t in tracks if t["group"] in group.split("+")]
                r = summarise(sel, check)
                lines.append(
                    f"| {kind} | {name} | {group} | {r['tracks']} | {r['mean']:.1f} | "
                    f"{r['median']:.0f} | {r['good']:.1%} | {r['bad']:.1%} | "
                    f"{r['good_per_track']:.1f} | {r['late_boxes']}, {r['late_bad']:.0%} | "
                    f"{r['ms']:.1f} |"
                )
    return lines


def sweep(
    tracks: list[dict], floor_groups: list[str], floor: float = 0.95, top: int = 3
) -> list[str]:
    """Check settings that keep >= ``floor`` of boxes at IoU > 0.5 in every floor group, longest
    tracks (good boxes per track over all scenes) first, the best ``top`` for each cap."""
    n = max(len(t["boxes"]) for t in tracks)

    def padded(key: str, fill: float) -> np.ndarray:
        out = np.full((len(tracks), n), fill)
        for i, t in enumerate(tracks):
            vals = [fill if b[key] is None else b[key] for b in t["boxes"]]
            out[i, : len(vals)] = vals
        return out

    lengths = np.array([len(t["boxes"]) for t in tracks])
    ious = padded("iou", 0.0)
    good = np.concatenate([np.zeros((len(tracks), 1)), np.cumsum(ious > 0.5, axis=1)], axis=1)
    total = np.concatenate([np.zeros((len(tracks), 1)), np.cumsum(ious >= 0, axis=1)], axis=1)
    rows = np.arange(len(tracks))
    groups = np.array([t["group"] for t in tracks])

    def first(fails: np.ndarray) -> np.ndarray:
        """Index of each track's first failing box (its length when none fails)."""
        hit = fails & (np.arange(n)[None, :] < lengths[:, None])
        return np.where(hit.any(axis=1), hit.argmax(axis=1), lengths)

    cuts: dict[str, dict] = {
        "appearance": {("none", -1.0): lengths},
        "step": {},
        "total": {},
        "score": {},
    }
    for app in ("hist", "hsv", "patch"):
        values = padded(app, 1.0)
        for th in (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9):
            cuts["appearance"][(app, th)] = first(values < th)
    for key, grid in (("step", (1.15, 1.25, 1.4, 1e9)), ("total", (1.5, 2.0, 3.0, 1e9))):
        values = padded(key, 1.0)
        for th in grid:
            cuts[key][th] = first(values > th)
    values = padded("score", 1.0)
    for th in (0.0, 0.9, 0.95, 0.97, 0.98):
        cuts["score"][th] = first(values < th)
    found = []
    for (app, ath), c_app in cuts["appearance"].items():
        for sth, c_step in cuts["step"].items():
            for tth, c_total in cuts["total"].items():
                if tth < sth:
                    continue
                for scth, c_score in cuts["score"].items():
                    base = np.minimum.reduce([c_app, c_step, c_total, c_score])
                    for cap in (5, 10, 15, 20, 30, n):
                        length = np.minimum(base, cap)
                        g, t = good[rows, length], total[rows, length]
                        shares = [
                            g[groups == f].sum() / max(1, t[groups == f].sum())
                            for f in floor_groups
                        ]
                        if min(shares) < floor:
                            continue
                        found.append(
                            (
                                g.sum() / len(tracks),
                                length.mean(),
                                min(shares),
                                app,
                                ath,
                                sth,
                                tth,
                                scth,
                                cap,
                            )
                        )
    found.sort(reverse=True)
    per_cap: dict[int, list[tuple]] = {}
    for f in found:
        per_cap.setdefault(f[-1], []).append(f)
    found = [f for cap in sorted(per_cap) for f in per_cap[cap][:top]]
    lines = [
        "| good boxes/track | mean len | worst floor group IoU>0.5 | appearance | min_appearance"
        " | max_scale_step | max_scale_total | nano_min_score | max_updates |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for f in found:
        lines.append(
            "| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in f) + " |"
        )
    return lines


def parse_check(text: str) -> dict:
    """``key=value,key=value`` -> a check dict (appearance is a string, the rest numbers)."""
    out: dict = {}
    for part in filter(None, text.split(",")):
        key, value = part.split("=")
        out[key] = value if key == "appearance" else float(value)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=12)
    parser.add_argument("--first-seed", type=int, default=FIRST_SEED, help="of the renders")
    parser.add_argument("--stride", type=int, default=2, help="start a track every N views")
    parser.add_argument("--steps", type=int, default=60, help="updates per track at most")
    parser.add_argument("--kinds", nargs="+", default=["kcf", "csrt", "nano"])
    parser.add_argument("--pad-ring", type=Path, help="the ring padded by pad_scene.py 3.0")
    parser.add_argument("--surveys", nargs="*", default=[], help="answered SITL survey dirs")
    parser.add_argument("--cache", type=Path, help="JSON of recorded tracks (read or written)")
    parser.add_argument("--check", action="append", default=[], metavar="NAME:K=V,...")
    parser.add_argument("--verify", action="store_true", help="re-run the default for real")
    parser.add_argument("--sweep", action="store_true", help="search check settings per backend")
    parser.add_argument("--floor", type=float, default=0.95, help="the sweep's IoU>0.5 share")
    args = parser.parse_args()
    cv2.setNumThreads(1)

    scenes = load_scenes(args.seeds, args.pad_ring, args.first_seed, tuple(args.surveys))
    results: dict[str, list[dict]] = {}
    if args.cache and args.cache.exists():
        results = json.loads(args.cache.read_text())
    for kind in args.kinds:
        if kind not in results:
            t0 = time.perf_counter()
            results[kind] = collect(kind, scenes, args.stride, args.steps)
            print(f"<!-- {kind}: {time.perf_counter() - t0:.0f} s -->", file=sys.stderr)
            if args.cache:
                args.cache.write_text(json.dumps(results))
    results = {k: results[k] for k in args.kinds}
    checks = standard_checks()
    for spec in args.check:
        name, _, text = spec.partition(":")
        checks[name] = parse_check(text)
    groups = ["render", "render far", "render clutter", "ring", "ring x3 padded", "sitl survey"]
    groups = [g for g in groups if any(s.group == g for s in scenes)]
    print("\n".join(table(results, [*groups, "+".join(groups)], checks)))
    for app in ("hist", "hsv", "patch"):
        print(f"\nappearance check {app}: {check_cost(scenes, app):.3f} ms")
    if args.sweep:
        floor = [g for g in ("render", "ring", "ring x3 padded") if g in groups]
        for kind, tracks in results.items():
            print(f"\n{kind}: IoU>0.5 >= {args.floor:.0%} on {', '.join(floor)}\n")
            print("\n".join(sweep(tracks, floor, args.floor)))
    if args.verify:
        verify(scenes, args.stride, results)


def as_check(config: TrackerConfig) -> dict:
    """The check settings of ``config``, for :func:`cut`."""
    check: dict = {
        "max_updates": config.max_updates,
        "max_scale_step": config.max_scale_step,
        "max_scale_total": config.max_scale_total,
        "min_score": config.nano_min_score if config.kind == "nano" else 0.0,
    }
    if config.appearance != "none":
        check.update(appearance=config.appearance, min_appearance=config.min_appearance)
    return check


def verify(scenes: list[Scene], stride: int, results: dict) -> None:
    """Re-run :class:`TrackerConfig`'s defaults and compare with the cut recorded tracks."""
    config = TrackerConfig()
    check = as_check(config)
    recorded = results[config.kind]
    mismatches = 0
    for t in recorded:
        real = follow(config, scenes[t["scene"]], t["start"], t["dir"], len(t["boxes"]) + 1)
        if len(real["boxes"]) != len(cut(t["boxes"], check)):
            mismatches += 1
    print(f"\nverify defaults ({config.kind}): {mismatches} of {len(recorded)} tracks differ")


if __name__ == "__main__":
    main()
