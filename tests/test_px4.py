"""The whole loop on a real autopilot: PX4 v1.16.2 SITL (SIH physics) from ../shared/px4.

``curiosity fly --sitl --px4`` replaces the project's kinematic vehicle by PX4: the simulated
camera renders from the pose PX4 reports, the simulated operator answers from the truth of
those frames, and the runner flies PX4 through MAVSDK like any vehicle. Once with PX4's gimbal
module (the runner must take control of the gimbal manager before PX4 accepts angles), then on
the stock airframe, which has no gimbal at all: refusals before arming (geofence, no way to
point the camera), a fixed-camera flight, and flights ended mid-orbit by Ctrl-C and by SIGKILL.
PX4 runs at 1x real time, so these are the slowest tests of the suite (about 2 minutes a
flight, 9 minutes in all).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from curiosity_cli import main
from flight.runtime import die_with_parent
from orbit.geometry import OrbitConfig
from tests.support.processes import REPO, SHARED, child_env, curiosity_command

TARBALL = SHARED / "px4" / "px4-sitl-sih-v1.16.2.tar.zst"
GCS_STREAM = "udpin:0.0.0.0:14550"
ORBIT = OrbitConfig()

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not TARBALL.exists(), reason=f"PX4 SITL not found at {TARBALL}"),
    pytest.mark.skipif(shutil.which("zstd") is None, reason="zstd not installed (tar --zstd)"),
]


@pytest.fixture(scope="module")
def px4_tree(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("px4")
    subprocess.run(["tar", "--zstd", "-xf", str(TARBALL), "-C", str(root)], check=True)
    return root / "px4-sitl"


def _wait_for_heartbeat(timeout_s: float) -> None:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(GCS_STREAM)
    try:
        if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout_s) is None:
            raise TimeoutError(f"PX4 sent no heartbeat on {GCS_STREAM} in {timeout_s:g} s")
    finally:
        conn.close()


@pytest.fixture()
def px4(px4_tree: Path, request: pytest.FixtureRequest) -> Iterator[subprocess.Popen[bytes]]:
    """A fresh PX4 instance 0 for one test; ``@pytest.mark.parametrize("px4", [True], indirect=
    True)`` starts it with PX4's gimbal module."""
    env = {**os.environ, "PX4_FRESH": "1", "PX4_GIMBAL": "1" if request.param else "0"}
    log = (px4_tree / "px4.log").open("ab")
    proc = subprocess.Popen(
        [str(px4_tree / "run_px4_sih.sh")], env=env, stdout=log, stderr=subprocess.STDOUT,
        start_new_session=True, preexec_fn=die_with_parent,
    )  # fmt: skip
    try:
        _wait_for_heartbeat(30.0)
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
        log.close()


def _fly(out: Path, *flags: str) -> tuple[int, dict[str, Any]]:
    status = main(["fly", "--sitl", "--px4", GCS_STREAM, *flags, "--out", str(out)])
    return status, json.loads((out / "summary.json").read_text())


def _check_orbit_on_px4(summary: dict[str, Any]) -> None:
    """Every arrival on the ring and facing the subject (PX4's own position control)."""
    for v in summary["visited"]:
        assert abs(v["radius_m"] - ORBIT.radius_m) <= 1.5, v
        assert abs(v["height_m"] - ORBIT.height_m) <= 1.5, v
        assert v["heading_error_deg"] <= 3.0, v


@pytest.mark.parametrize("px4", [True], indirect=True)
def test_the_whole_loop_on_px4_with_its_gimbal(tmp_path: Path, px4: Any) -> None:
    out = tmp_path / "gimbal"
    status, summary = _fly(out, "--steps", "3", "--policy", "jump7")
    assert status == 0, summary["faults"]
    assert summary["camera_mount"].startswith("gimbal")  # found, and control taken
    assert summary["safe_state"] == "returned and landed"
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    _check_orbit_on_px4(summary)
    # The simulated operator answered from the truth of frames rendered at PX4's pose, and
    # the answer trained the detector: agent, trainee, operator and recording on PX4.
    assert summary["accepted_replies"] >= 1 and summary["training_rounds"] >= 1
    assert len(summary["ap"]) >= 2
    assert (out / "flight.rrd").stat().st_size > 0


@pytest.mark.parametrize("px4", [False], indirect=True)
def test_px4_without_a_gimbal_needs_a_fixed_camera_pitch(
    tmp_path: Path, px4: Any, capsys: pytest.CaptureFixture
) -> None:
    status, fenced = _fly(tmp_path / "fence", "--max-radius", "100", "--camera-pitch", "-30")
    assert status == 3 and "geofence" in capsys.readouterr().out  # the far points: 132 m
    assert fenced["steps"] == 0 and fenced["visited"] == []

    started = time.monotonic()
    status, refused = _fly(tmp_path / "refused", "--steps", "2", "--policy", "orbit")
    assert status == 3 and "no gimbal manager answered" in capsys.readouterr().out
    assert refused["steps"] == 0
    assert refused["final"] in (None, {"armed": False, "landed": "ON_GROUND"})
    assert time.monotonic() - started < 60  # refused before arming, not after a takeoff

    status, summary = _fly(
        tmp_path / "fixed", "--steps", "2", "--policy", "orbit", "--camera-pitch", "-30"
    )
    assert status == 0, summary["faults"]
    assert summary["camera_mount"].startswith("fixed camera at -30 deg")
    assert summary["safe_state"] == "returned and landed"
    _check_orbit_on_px4(summary)


def _px4_state(conn: Any) -> tuple[bool, int] | None:
    """(armed, landed state) from PX4's next HEARTBEAT and EXTENDED_SYS_STATE, or None."""
    from pymavlink import mavutil

    armed, landed = None, None
    deadline = time.monotonic() + 5
    while (armed is None or landed is None) and time.monotonic() < deadline:
        msg = conn.recv_match(type=["HEARTBEAT", "EXTENDED_SYS_STATE"], blocking=True, timeout=1)
        if msg is None or msg.get_srcComponent() != 1:
            continue
        if msg.get_type() == "HEARTBEAT":
            armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        else:
            landed = msg.landed_state
    return None if armed is None or landed is None else (armed, landed)


@pytest.mark.parametrize("px4", [False], indirect=True)
@pytest.mark.parametrize("how", ["SIGINT", "SIGKILL"])
def test_a_flight_ended_mid_orbit_leaves_px4_landed(tmp_path: Path, px4: Any, how: str) -> None:
    """Ctrl-C: the runner brings PX4 home itself and exits 130. SIGKILL cannot be handled:
    PX4's data-link-loss failsafe, which the runner turned on before arming (PX4's SITL ships
    with it off), must bring the vehicle back. Either way PX4's own telemetry, read once the
    runner and its simulator are gone, ends landed and disarmed."""
    from pymavlink import mavutil

    out = tmp_path / how
    flags = ["--px4", GCS_STREAM, "--camera-pitch", "-30", "--steps", "30", "--policy", "orbit"]
    proc = subprocess.Popen(
        curiosity_command("fly", "--sitl", *flags, "--out", str(out)),
        stderr=subprocess.PIPE, text=True, cwd=REPO, env=child_env(),
    )  # fmt: skip
    lines: list[str] = []
    begun = threading.Event()

    def drain() -> None:  # the runner must never block on a full pipe
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "orbit begins" in line:
                begun.set()

    threading.Thread(target=drain, daemon=True).start()
    try:
        assert begun.wait(timeout=180), lines[-5:]  # PX4's takeoff and transit: a bound
        time.sleep(3.0)  # mid-orbit
        proc.send_signal(signal.Signals[how])
        status = proc.wait(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert status == (130 if how == "SIGINT" else -signal.SIGKILL)
    assert not any("Traceback" in line for line in lines)
    conn = mavutil.mavlink_connection(GCS_STREAM)
    try:
        if how == "SIGKILL":  # left in the air: PX4 alone must come home
            assert _px4_state(conn) == (True, mavutil.mavlink.MAV_LANDED_STATE_IN_AIR)
        else:
            summary = json.loads((out / "summary.json").read_text())
            assert summary["safe_state"] == "returned and landed" and summary["signals"] == [how]
        deadline = time.monotonic() + 240  # link-loss delay, return, descent: a bound
        state = None
        while time.monotonic() < deadline:
            state = _px4_state(conn)
            if state == (False, mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND):
                break
        assert state == (False, mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND)
    finally:
        conn.close()
