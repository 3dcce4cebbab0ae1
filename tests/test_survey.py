"""The survey flight and recorded scenes of any size, end to end with real parts.

``curiosity survey --sitl`` flies the SITL (a subprocess reached over MAVLink and HTTP, as in
tests/test_flight.py) once around the orbit; the simulator's own rendered exploration space of
the same orbit (``DIR/sitl_truth``) is the truth the surveyed views are checked against. The
recording must then be refused until every view is annotated, and evaluate on it afterwards.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agent.evaluate import check_scenes
from curiosity_cli import main
from flight.broker import free_port
from orbit.coco import RecordingError, read_space, set_annotation, write_space
from orbit.geometry import OrbitConfig
from orbit.space import ExplorationSpace, SquareCrop, square_resized, trainee_view
from tests.support.processes import sitl_world

ORBIT = OrbitConfig()
CLOCK_RATE = "12"


@pytest.fixture(scope="module")
def surveyed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("survey") / "scene"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        argv = ["survey", "--sitl", "--seed", "1", "--clock-rate", CLOCK_RATE]
        status = main([*argv, "--settle", "0.05", "--out", str(out)])
    assert status == 0
    return {
        "dir": out,
        "line": json.loads(printed.getvalue().strip().splitlines()[-1]),
        "truth": read_space(out / "sitl_truth"),
        "doc": json.loads((out / "annotations.json").read_text()),
    }


@pytest.mark.slow
def test_survey_flies_every_view_and_lands(surveyed: dict[str, Any]) -> None:
    line, doc = surveyed["line"], surveyed["doc"]
    assert line["views"] == 30 and line["out"] == str(surveyed["dir"])
    assert line["safe_state"] == "returned and landed"
    summary = json.loads((surveyed["dir"] / "survey.json").read_text())
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"} and summary["faults"] == []
    images = doc["images"]
    assert len(images) == 30 and doc["annotations"] == []
    assert all(img["annotated"] is False for img in images)
    for i, img in enumerate(images):
        assert img["azimuth_deg"] == pytest.approx(12.0 * i)
        wrapped = (img["measured_azimuth_deg"] - 12.0 * i + 180.0) % 360.0 - 180.0
        assert abs(wrapped) <= 2.0, img
        assert img["position_error_m"] <= 1.0, img
    assert line["max_position_error_m"] == max(img["position_error_m"] for img in images)
    frame_ids = [img["frame_id"] for img in images]
    assert frame_ids == sorted(set(frame_ids)), "one fresh frame per view, in order"
    info = doc["info"]
    assert info["kind"] == "survey" and info["standoff_m"] == 60 and info["elevation_deg"] == 30
    assert {"lat_deg", "lon_deg", "alt_amsl_m"} <= info["subject"].keys()


@pytest.mark.slow
def test_surveyed_views_match_the_simulators_rendered_views(surveyed: dict[str, Any]) -> None:
    views = read_space(surveyed["dir"], require_annotated=False).views.astype(np.int16)
    truth = surveyed["truth"].views.astype(np.int16)
    # The camera's native frames (256 px), not the trainee's 128 px views of them.
    assert views.shape == truth.shape == (30, 256, 256, 3)
    assert {(img["width"], img["height"]) for img in surveyed["doc"]["images"]} == {(256, 256)}
    same = np.abs(views - truth).mean(axis=(1, 2, 3))
    opposite = np.abs(views - np.roll(truth, 15, axis=0)).mean(axis=(1, 2, 3))  # 180 deg away
    assert (same < 0.3 * opposite).all(), (same.round(1), opposite.round(1))


@pytest.mark.slow
def test_a_varied_world_is_surveyed_as_the_simulator_photographs_it(
    surveyed: dict[str, Any], tmp_path: Path
) -> None:
    """``--style varied --props 2`` reaches the live camera: the surveyed frames are the
    simulator's varied renders of the same seed (its truth, with noise drawn frame by frame),
    not the flat world's."""
    out = tmp_path / "varied"
    argv = ["survey", "--sitl", "--seed", "1", "--clock-rate", CLOCK_RATE, "--settle", "0.05"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main([*argv, "--style", "varied", "--props", "2", "--out", str(out)]) == 0
    views = read_space(out, require_annotated=False).views.astype(np.int16)
    truth = read_space(out / "sitl_truth").views.astype(np.int16)
    flat = surveyed["truth"].views.astype(np.int16)
    same = np.abs(views - truth).mean(axis=(1, 2, 3))
    other = np.abs(views - flat).mean(axis=(1, 2, 3))
    assert (same < 0.3 * other).all(), (same.round(1), other.round(1))
    world = sitl_world(out / "sitl.log")
    assert world["style"] == "varied" and len(world["props"]) == 2


@pytest.mark.slow
def test_unannotated_survey_is_refused_then_evaluates_once_annotated(
    surveyed: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene, truth = tmp_path / "scene", surveyed["truth"]
    shutil.copytree(surveyed["dir"], scene, ignore=shutil.ignore_patterns("sitl_truth"))
    with pytest.raises(RecordingError, match="30 views not annotated"):
        read_space(scene)
    evaluate = ["evaluate", "--scenes", str(scene), "--starts", "2", "--budget", "20"]
    evaluate += ["--strategies", "jump7,orbit", "--out", str(tmp_path / "eval")]
    for left in (list(range(30)), [17]):
        with pytest.raises(SystemExit) as exc:
            main(evaluate)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "--scenes" in err and f"view_{left[0]:02d}.png" in err
        assert f"{len(left)} views not annotated" in err
        for view in [v for v in left if v != 17]:
            set_annotation(scene, view + 1, truth.box(view), operator="sitl truth")
    set_annotation(scene, 18, truth.box(17), operator="sitl truth")
    loaded = read_space(scene)
    assert np.allclose(loaded.boxes, truth.boxes, equal_nan=True, atol=1e-3)  # native pixels
    shown = square_resized(loaded)  # what evaluate replays: the trainee's views of them
    assert shown.views.shape == (30, 128, 128, 3)
    assert np.allclose(shown.boxes, truth.boxes / 2, equal_nan=True, atol=1e-3)
    assert main(evaluate) == 0
    assert "| jump7 |" in capsys.readouterr().out
    table = (tmp_path / "eval" / "table.md").read_text()
    assert "| jump7 |" in table and "| orbit |" in table
    results = json.loads((tmp_path / "eval" / "results.json").read_text())
    episodes = results["strategies"]["orbit"]["episodes"]
    assert [e["start_view"] for e in episodes] == [0, 15]


@pytest.mark.slow
def test_dead_camera_or_fence_refuses_before_arming(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
    start_sitl: Any,
) -> None:
    """Both pre-flight checks stop the survey on the ground, with a clear message."""
    info = start_sitl(seed=0, clock_rate=float(CLOCK_RATE)).info
    base = ["survey", "--connect", info["mavlink"]]
    base += ["--subject", ",".join(map(str, info["subject"])), "--frame-timeout", "1.5"]
    dead = f"http://127.0.0.1:{free_port()}/stream.mjpg"
    assert main([*base, "--camera", dead, "--out", str(tmp_path / "cam")]) == 5
    assert "camera failed" in caplog.text and dead in caplog.text
    fence = ["--camera", info["camera"], "--max-radius", "100"]
    assert main([*base, *fence, "--out", str(tmp_path / "fence")]) == 3
    assert "refused: geofence" in capsys.readouterr().out
    for name, fault in (("cam", "CameraTimeout"), ("fence", "GeofenceError")):
        summary = json.loads((tmp_path / name / "survey.json").read_text())
        assert summary["safe_state"] == "on ground", summary
        assert summary["final"]["armed"] is False and summary["views"] == 0
        assert summary["faults"][0].startswith(fault)
        assert not (tmp_path / name / "annotations.json").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sitl", "--standoff", "0"], "--standoff: OrbitConfig.distance_m must be > 0"),
        (["--sitl", "--elevation", "90"], "--elevation: OrbitConfig.elevation_deg must be in"),
        (["--sitl", "--settle", "-1"], "--settle: settle_s must be >= 0"),
        (["--subject", "1,2"], "--subject: expected LAT,LON,ALT_AMSL"),
        (["--connect", "udpin://0.0.0.0:14540"], "--subject and --camera required"),
        (["--sitl", "--camera", "http://x/s.mjpg"], "--sitl starts its own vehicle and camera"),
    ],
)
def test_bad_arguments_exit_2_naming_them(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["survey", *args, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.slow
def test_a_survey_directory_is_never_overwritten(
    surveyed: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["survey", "--sitl", "--out", str(surveyed["dir"])])
    assert exc.value.code == 2 and "holds a survey already" in capsys.readouterr().err


def _space(views: np.ndarray, boxes: list[list[float] | None]) -> ExplorationSpace:
    n = len(views)
    return ExplorationSpace(
        views=views,
        boxes=np.array([b if b is not None else [np.nan] * 4 for b in boxes], dtype=np.float64),
        azimuths_deg=ORBIT.azimuths_deg()[:n],
        visible_fraction=np.full(n, np.nan),
    )


def test_square_resized_crops_the_centre_and_moves_boxes() -> None:
    # 160x120 frames: the centre 120x120 square is grey, the 20 px margins red (cut away).
    views = np.zeros((3, 120, 160, 3), dtype=np.uint8)
    views[..., 0] = 255
    views[:, :, 20:140] = 90
    boxes = [[30.0, 10.0, 70.0, 50.0], [0.0, 10.0, 30.0, 50.0], [10.0, 10.0, 50.0, 50.0]]
    out = square_resized(_space(views, boxes), 128)
    assert out.views.shape == (3, 128, 128, 3) and (out.views == 90).all()
    k = 128 / 120
    assert np.allclose(out.boxes[0], np.array([10, 10, 50, 50]) * k)  # inside: shifted, scaled
    assert np.isnan(out.boxes[1]).all()  # two thirds cut away: "no subject"
    assert np.allclose(out.boxes[2], np.array([0, 10, 30, 50]) * k)  # a quarter cut: clipped
    assert out.metadata["square_resized"]["crop_xy_side"] == [20, 0, 120]
    square = _space(np.zeros((2, 128, 128, 3), np.uint8), [None, None])
    assert square_resized(square, 128) is square


@pytest.mark.parametrize(
    ("hw", "native_box", "view_box"),
    [
        # the SITL camera's 256 px frame: exactly half
        ((256, 256), [40.0, 60.0, 200.0, 180.0], [20.0, 30.0, 100.0, 90.0]),
        # a 720p frame: the centred 720 px square (x from 280) at 128/720
        ((720, 1280), [600.0, 200.0, 760.0, 440.0], [v * 8 / 45 for v in (320, 200, 480, 440)]),
    ],
)
def test_a_box_drawn_on_a_native_frame_lands_on_the_trainee_view(
    hw: tuple[int, int], native_box: list[float], view_box: list[float]
) -> None:
    """The operator's box, drawn in the camera frame's pixels, covers the same pixels of the
    trainee's 128 px view as the subject it was drawn around."""
    h, w = hw
    frame = np.zeros((h, w, 3), np.uint8)
    x0, y0, x1, y1 = (int(v) for v in native_box)
    frame[y0:y1, x0:x1] = 255  # the subject, exactly where the operator boxed it
    view, box = trainee_view(frame, np.array(native_box))
    assert view.shape == (128, 128, 3) and box is not None
    np.testing.assert_allclose(box, view_box, atol=1e-9)
    ys, xs = np.nonzero(view[..., 0] > 127)  # where the subject is in the view
    np.testing.assert_allclose([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], box, atol=1.0)
    crop = SquareCrop.of(frame)
    np.testing.assert_allclose(crop.box_to_frame(box), native_box, atol=1e-9)  # and back
    np.testing.assert_allclose(crop.box_to_frame(np.stack([box, box])), [native_box] * 2)
    assert trainee_view(frame)[1] is None
    if w > h:  # a box mostly in the margin the crop cuts away: "not visible" to the trainee
        assert trainee_view(frame, np.array([0.0, 0.0, 300.0, 100.0]))[1] is None
    square = trainee_view(view, box)  # a view already is one: unchanged
    assert square[0] is view and np.allclose(square[1], box)


def test_recorded_scenes_of_any_size_load_at_the_trainees_size(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    views = rng.integers(0, 255, (30, 180, 320, 3), dtype=np.uint8)  # 16:9
    boxes = [[150.0, 60.0, 190.0, 120.0] if i % 2 else None for i in range(30)]
    write_space(_space(views, boxes), tmp_path / "wide")
    space = check_scenes((str(tmp_path / "wide"),), 30, 128)[str(tmp_path / "wide")]
    assert space.views.shape == (30, 128, 128, 3)
    assert np.allclose(space.boxes[1], (np.array([150, 60, 190, 120]) - [70, 0, 70, 0]) * 128 / 180)
    assert np.isnan(space.boxes[0]).all()


def test_per_image_extras_are_written_kept_by_answers_and_never_clash(tmp_path: Path) -> None:
    space = _space(np.zeros((30, 64, 64, 3), np.uint8), [None] * 30)
    extras = [{"frame_id": 100 + i, "position_error_m": 0.1} for i in range(30)]
    write_space(space, tmp_path / "s", annotated=False, extras=extras)
    set_annotation(tmp_path / "s", 3, np.array([1.0, 2.0, 30.0, 40.0]), operator="op")
    images = json.loads((tmp_path / "s" / "annotations.json").read_text())["images"]
    assert [img["frame_id"] for img in images] == [100 + i for i in range(30)]
    assert images[2]["annotated"] is True and images[2]["frame_id"] == 102
    with pytest.raises(ValueError, match="overwrite"):
        write_space(space, tmp_path / "t", extras=[{"azimuth_deg": 1.0}] * 30)


@pytest.mark.slow
def test_a_survey_cut_short_keeps_what_it_captured(tmp_path: Path, start_sitl: Any) -> None:
    """The vehicle vanishes mid-orbit: the error names the link, the frames flown stay."""
    import asyncio

    from flight.survey import PARTIAL, SurveyConfig, survey
    from flight.vehicle_link import LinkConfig, LinkError

    out = tmp_path / "cut"
    sitl = start_sitl(seed=2, clock_rate=float(CLOCK_RATE))
    info = sitl.info
    config = SurveyConfig(
        connect=info["mavlink"],
        camera=info["camera"],
        subject=tuple(info["subject"]),
        out=out,
        settle_s=0.05,
        frame_timeout_s=2.0,
        link=LinkConfig(command_timeout_s=1.0, link_timeout_s=1.5),
    )

    captured: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: captured.append(record.getMessage())  # type: ignore[method-assign]
    survey_log = logging.getLogger("flight.survey")
    level = survey_log.level
    survey_log.setLevel(logging.INFO)
    survey_log.addHandler(handler)

    async def survey_and_kill() -> None:
        async def killer() -> None:  # once view 3 is captured, the vehicle vanishes
            while not any(m.startswith("view 3:") for m in captured):
                await asyncio.sleep(0.05)
            sitl.kill()

        kill = asyncio.create_task(killer())
        try:
            await asyncio.wait_for(survey(config), 90.0)
        finally:
            kill.cancel()

    try:
        with pytest.raises((LinkError, TimeoutError)):
            asyncio.run(survey_and_kill())
    finally:
        survey_log.removeHandler(handler)
        survey_log.setLevel(level)
    summary = json.loads((out / "survey.json").read_text())
    assert 4 <= summary["views"] < 30 and summary["faults"]
    kept = sorted(p.name for p in (out / PARTIAL).glob("*.png"))
    assert kept == [f"view_{v['view']:02d}.png" for v in summary["per_view"]]
    assert not (out / "annotations.json").exists()  # too few views to be a scene
