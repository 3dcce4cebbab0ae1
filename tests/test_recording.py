"""flight.recording writes a Rerun 0.41 file that reads back with the entities, steps and values
the flight runner logged (read back with rr.chunk.RrdReader, the 0.41 read API)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from flight import recording
from orbit.geometry import OrbitConfig
from tests.support.data import solid_jpeg
from trainee.detector import Detections

STEPS = 6


def _jpeg(step: int) -> bytes:
    return solid_jpeg(20 * step, 64, 80)


def _read(path: Path) -> dict[str, list[dict[str, object]]]:
    """Rows per entity path, each row a dict of column -> value (timestamps as int ns)."""
    rows: dict[str, list[dict[str, object]]] = defaultdict(list)
    for chunk in rr.chunk.RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns = {}
        for name in batch.schema.names:
            column = batch.column(name)
            if pa.types.is_timestamp(column.type):
                column = column.cast(pa.int64())
            columns[name] = column.to_pylist()
        for i in range(batch.num_rows):
            rows[chunk.entity_path].append({k: v[i] for k, v in columns.items()})
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda r: r.get("step") or 0)
    return rows


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[dict]]]:
    out = tmp_path_factory.mktemp("flight")
    rec = recording.open_recording(out, "mission-test")
    orbit = OrbitConfig()
    recording.log_orbit(rec, orbit.camera_positions(), (0.0, 0.0, 0.0))
    for step in range(STEPS):
        wall = 1_700_000_000.0 + step
        gt = None if step == 3 else [10.0, 12.0, 30.0, 40.0]
        det = (
            None
            if step == 4
            else Detections(np.array([[5, 5, 20, 25.0], [0, 0, 90, 9]]), np.array([0.9, 0.35]))
        )
        recording.log_frame(rec, step, wall, _jpeg(step), 80, 64, gt, [11, 13, 31, 41], det)
        recording.log_vehicle(
            rec, step, orbit.camera_position(step), orbit.yaw_to_centre_deg(step), wall_time=wall
        )
        recording.log_event(
            rec, step, f"step {step}: ask", "warning" if step == 2 else "info", wall_time=wall
        )
        recording.log_scalars(rec, step, wall_time=wall, interactions=step, ap=step / 10)
    recording.close_recording(rec)
    path = out / "flight.rrd"
    return path, _read(path)


def test_entities_and_steps(written: tuple[Path, dict]) -> None:
    path, rows = written
    assert path.exists()
    per_step = [
        "/camera/image",
        "/camera/image/truth",
        "/camera/image/track",
        "/camera/image/detections",
        "/world/vehicle",
        "/world/trail",
        "/events",
        "/metrics/interactions",
        "/metrics/ap",
    ]
    for entity in per_step:
        assert [r["step"] for r in rows[entity]] == list(range(STEPS)), entity
        walls = [r["wall"] for r in rows[entity]]
        assert walls == [int((1_700_000_000 + s) * 1e9) for s in range(STEPS)], entity
    for entity in ("/world/orbit", "/world/orbit/views", "/world/subject", "/world/vehicle/nose"):
        assert len(rows[entity]) == 1 and "step" not in rows[entity][0], entity
    reader = rr.chunk.RrdReader(path)
    assert [s.recording_id for s in reader.recordings()] == ["mission-test"]
    assert len(reader.blueprints()) == 1


def test_values(written: tuple[Path, dict]) -> None:
    _, rows = written
    images = rows["/camera/image"]
    assert bytes(images[2]["EncodedImage:blob"][0]) == _jpeg(2)
    assert images[0]["EncodedImage:media_type"] == ["image/jpeg"]
    truth = rows["/camera/image/truth"]
    assert truth[0]["Boxes2D:centers"] == [[20.0, 26.0]]
    assert truth[0]["Boxes2D:half_sizes"] == [[10.0, 14.0]]
    assert truth[3]["Boxes2D:centers"] == []  # no truth: an empty batch clears the old box
    det = rows["/camera/image/detections"]
    assert det[0]["Boxes2D:labels"] == ["0.90", "0.35"]
    assert det[0]["Boxes2D:half_sizes"][1] == [40.0, 4.5]  # clipped to the 80 px width
    assert det[4]["Boxes2D:labels"] == []
    ap = [r["Scalars:scalars"][0] for r in rows["/metrics/ap"]]
    assert ap == pytest.approx([s / 10 for s in range(STEPS)])
    events = rows["/events"]
    assert events[2]["TextLog:level"] == ["WARN"] and events[0]["TextLog:level"] == ["INFO"]
    assert events[5]["TextLog:text"] == ["step 5: ask"]
    translation = rows["/world/vehicle"][0]["Transform3D:translation"][0]
    assert translation == pytest.approx(list(OrbitConfig().camera_position(0)), abs=1e-4)
    ring = rows["/world/orbit"][0]["LineStrips3D:strips"][0]
    assert len(ring) == OrbitConfig().n_views + 1  # closed


def test_rrd_verify(written: tuple[Path, dict]) -> None:
    path, _ = written
    exe = Path(sys.executable).with_name("rerun")
    cli = str(exe) if exe.exists() else shutil.which("rerun")
    if cli is None:
        pytest.skip("no rerun CLI")
    done = subprocess.run(
        [cli, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
