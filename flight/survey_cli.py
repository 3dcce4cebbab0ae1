"""``curiosity survey``: record the orbit once, against a vehicle or against a SITL it starts.

It shares its vehicle, orbit and geofence options with ``fly`` (:mod:`flight.vehicle_args`).
Heavy imports (MAVSDK, OpenCV) stay inside the command, so ``--help`` and argument errors are
instant.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
from pathlib import Path
from typing import Any

from flight.configs import SurveyConfig
from flight.sitl_process import SitlStartError
from flight.vehicle_args import (
    add_vehicle_arguments,
    check_vehicle_arguments,
    on_sitl_clock,
    sitl_endpoints,
    sitl_process_config,
    sitl_start_failed,
    vehicle_configs,
)
from orbit.cli_args import add_config_flags, config_error, given_values

log = logging.getLogger(__name__)

SURVEY_FLAGS = {"settle_s": "--settle", "frame_timeout_s": "--frame-timeout"}
"""SurveyConfig fields with a flag of their own (the rest are the shared vehicle options)."""


def add_survey_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Fly the 30 orbit points once, take one settled camera frame at each and write DIR as "
        "a scene directory (COCO, every view waiting for the operator's answer) plus "
        "DIR/survey.json. With --sitl, starts the simulator and surveys it (its rendered truth "
        "lands in DIR/sitl_truth). Exit status 3: refused before arming (the geofence, or no "
        "gimbal and no --camera-pitch); 4: the vehicle link "
        "failed; 5: the camera failed (the vehicle is brought home first)."
    )
    add_vehicle_arguments(p, "survey")
    add_config_flags(p, SurveyConfig, SURVEY_FLAGS, flags=SURVEY_FLAGS)
    p.add_argument("--out", type=Path, required=True, help="scene directory to create")


def survey_config(args: argparse.Namespace, **overrides: Any) -> SurveyConfig:
    """The survey the arguments describe (raises ValueError naming a bad field)."""
    values = dict(
        connect=args.connect,
        camera=args.camera,
        subject=args.subject,
        out=args.out,
        **vehicle_configs(args),
        **given_values(args, SURVEY_FLAGS),
    )
    values.update(overrides)
    return SurveyConfig(**values)


def sitl_survey_config(args: argparse.Namespace, info: dict, **overrides: Any) -> Any:
    """The survey of a running ``curiosity sitl``."""
    return on_sitl_clock(survey_config(args, **sitl_endpoints(info), **overrides), info)


def survey_sitl(args: argparse.Namespace) -> dict[str, Any]:
    """Start the simulator (its truth in DIR/sitl_truth), survey it, stop it."""
    from flight.sitl_process import running_sitl
    from flight.survey import survey

    sitl_cfg = sitl_process_config(
        args,
        space_out=args.out / "sitl_truth",
        log_path=args.out / "sitl.log",
    )
    with running_sitl(sitl_cfg) as sitl:
        return asyncio.run(survey(sitl_survey_config(args, sitl.info)))


def run_survey(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from flight.camera import CameraTimeout, StreamError
    from flight.geofence import GeofenceError
    from flight.preflight import MountError
    from flight.survey import SurveyError, survey
    from flight.vehicle_link import LinkError
    from orbit.coco import ANNOTATIONS

    given = [n for n in ("connect", "subject", "camera") if getattr(args, n) is not None]
    if args.sitl and given:
        parser.error(f"--sitl starts its own vehicle and camera: drop --{' and --'.join(given)}")
    if not args.sitl and len(given) < 3:
        missing = [n for n in ("connect", "subject", "camera") if n not in given]
        parser.error(f"without --sitl, --{' and --'.join(missing)} required")
    check_vehicle_arguments(args, parser)
    try:
        SurveyConfig(
            connect="",
            camera="",
            subject=(0, 0, 0),
            out=args.out,
            **given_values(args, SURVEY_FLAGS),
        )
    except ValueError as exc:
        config_error(parser, exc, SURVEY_FLAGS, SURVEY_FLAGS)
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} exists and is not a directory")
    if (args.out / ANNOTATIONS).exists():
        parser.error(f"--out {args.out} holds a survey already: choose another directory")
    try:
        result = survey_sitl(args) if args.sitl else asyncio.run(survey(survey_config(args)))
    except SitlStartError as exc:
        return sitl_start_failed(exc, parser)
    except (GeofenceError, MountError) as exc:  # refused before arming
        print(f"refused: {exc}")
        return 3
    except (CameraTimeout, StreamError, SurveyError) as exc:
        log.error("camera failed: %s (see %s/survey.json)", exc, args.out)
        return 5
    except (LinkError, TimeoutError) as exc:
        log.error("vehicle link failed: %s (see %s/survey.json)", exc, args.out)
        return 4
    except KeyboardInterrupt:
        log.warning("interrupted: the vehicle was brought to a safe state (see survey.json)")
        return 130
    keep = ("views", "max_position_error_m", "max_azimuth_error_deg", "safe_state", "wall_s")
    print(json.dumps({"out": str(args.out), **{k: result[k] for k in keep}}))
    return 0


__all__ = [
    "add_survey_arguments",
    "run_survey",
    "sitl_survey_config",
    "survey_config",
    "survey_sitl",
]
