"""The whole loop on a real autopilot: PX4 v1.16.2 SITL (SIH physics) from ../shared/px4.

``curiosity fly --sitl --px4`` replaces the project's kinematic vehicle by PX4: the simulated
camera renders from the pose PX4 reports, the simulated operator answers from the truth of
those frames, and the runner flies PX4 through MAVSDK like any vehicle, its orbit moves as
offboard arcs. Twelve agent steps with PX4's gimbal module (the runner must take control of
the gimbal manager before PX4 accepts angles), twelve orbit steps on the stock airframe, which
has no gimbal, after its refusals before arming (geofence, no way to point the camera); then
flights cut short on PX4 (Ctrl-C, SIGKILL, the camera stream dying, PX4's battery failsafe),
each ending with PX4 landed and disarmed by its own telemetry and completed by ``fly
--resume``. PX4 runs at 1x real time: these are the slowest tests of the suite (about 25
minutes in all).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from curiosity_cli import main
from flight.runtime import die_with_parent
from orbit.geometry import OrbitConfig
from tests.support.data import read_jsonl, steps_per_entity
from tests.support.processes import SHARED, Runner, sitl_world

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


class PX4:
    """One PX4 SITL instance 0, restartable (a power cycle: its parameters kept)."""

    def __init__(self, tree: Path, gimbal: bool) -> None:
        self.tree, self.gimbal = tree, gimbal
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, fresh: bool = True) -> None:
        env = {**os.environ, "PX4_FRESH": "1" if fresh else "0"}
        env["PX4_GIMBAL"] = "1" if self.gimbal else "0"
        with (self.tree / "px4.log").open("ab") as log:
            self.proc = subprocess.Popen(
                [str(self.tree / "run_px4_sih.sh")], env=env, stdout=log,
                stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=die_with_parent,
            )  # fmt: skip
        _wait_for_heartbeat(30.0)

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)
        self.proc = None

    def power_cycle(self) -> None:
        """Off and on again, as after a battery swap; parameters and home are kept."""
        self.stop()
        self.start(fresh=False)


@pytest.fixture()
def px4(px4_tree: Path, request: pytest.FixtureRequest) -> Iterator[PX4]:
    """A fresh PX4 instance 0 for one test; ``@pytest.mark.parametrize("px4", [True], indirect=
    True)`` starts it with PX4's gimbal module."""
    autopilot = PX4(px4_tree, gimbal=bool(request.param))
    try:
        autopilot.start()
        yield autopilot
    finally:
        autopilot.stop()


def _fly(out: Path, *flags: str) -> tuple[int, dict[str, Any]]:
    status = main(["fly", "--sitl", "--px4", GCS_STREAM, *flags, "--out", str(out)])
    return status, json.loads((out / "summary.json").read_text())


def _resume(out: Path) -> tuple[int, dict[str, Any]]:
    status = main(["fly", "--resume", str(out)])
    return status, json.loads((out / "summary.json").read_text())


def _check_frames_on_px4(summary: dict[str, Any]) -> None:
    """Every frame taken on the ring and facing the subject (PX4's own position control):
    radius, height and heading within 1.5 m, 1.5 m and 5 degrees."""
    assert summary["framed"], summary["faults"]
    for f in summary["framed"]:
        assert abs(f["radius_m"] - ORBIT.radius_m) <= 1.5, f
        assert abs(f["height_m"] - ORBIT.height_m) <= 1.5, f
        assert f["heading_error_deg"] <= 5.0, f


def _print_moves(what: str, summary: dict[str, Any]) -> None:
    moving = summary["timings"].get("moving")
    if moving:
        print(f"{what}: {moving['count']} moves ({summary['orbit_moves']}), median "
              f"{moving['median_s']:.2f} s, p95 {moving['p95_s']:.2f} s")  # fmt: skip


def _set_params(**values: float | int) -> None:
    """Set PX4 parameters over its ground-station stream (before a flight: the simulator's
    pose source listens on that port while one runs)."""
    from pymavlink import mavutil

    m = mavutil.mavlink
    conn = mavutil.mavlink_connection(GCS_STREAM)
    try:
        assert conn.wait_heartbeat(timeout=30) is not None
        for name, value in values.items():
            if isinstance(value, int):  # PX4 sends and takes INT32 parameters bytewise
                raw, kind = struct.unpack("<f", struct.pack("<i", value))[0], m.MAV_PARAM_TYPE_INT32
            else:
                raw, kind = float(value), m.MAV_PARAM_TYPE_REAL32
            for _ in range(5):
                conn.mav.param_set_send(conn.target_system, 1, name.encode(), raw, kind)
                echo = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
                while echo is not None and echo.param_id != name:
                    echo = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
                if echo is not None and echo.param_value == raw:
                    break
            else:
                raise AssertionError(f"PX4 did not take {name} = {value}")
    finally:
        conn.close()


@pytest.mark.parametrize("px4", [True], indirect=True)
def test_twelve_agent_steps_on_px4_with_its_gimbal_in_a_varied_world(
    tmp_path: Path, px4: Any
) -> None:
    out = tmp_path / "gimbal"
    look = ("--style", "varied", "--props", "2")  # textures, light, haze, sensor; two models
    status, summary = _fly(out, "--steps", "12", "--stop-when-idle", "0", *look)  # shipped agent
    assert status == 0, summary["faults"]
    assert summary["policy"] == "agent" and summary["steps"] == 12
    assert summary["camera_mount"].startswith("gimbal")  # found, and control taken
    assert summary["orbit_moves"] == "arc"
    assert summary["autopilot_fence"].endswith("uploaded")
    assert summary["safe_state"] == "returned and landed"
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    _check_frames_on_px4(summary)
    assert len(summary["framed"]) == 13  # before the first step and after each
    # The simulated operator answered from the truth of frames rendered at PX4's pose, and
    # the answer trained the detector: agent, trainee, operator and recording on PX4.
    assert summary["accepted_replies"] >= 1 and summary["training_rounds"] >= 1
    assert len(summary["ap"]) >= 2
    assert steps_per_entity(out / "flight.rrd")["/camera/image"] == list(range(12))
    world = sitl_world(out / "sitl.log")  # what the camera on PX4's pose photographed
    assert world["style"] == "varied" and len(world["props"]) == 2
    _print_moves("PX4 with gimbal, agent", summary)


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

    flags = ("--steps", "12", "--policy", "orbit", "--camera-pitch", "-30")
    status, summary = _fly(tmp_path / "fixed", *flags)
    assert status == 0, summary["faults"]
    assert summary["camera_mount"].startswith("fixed camera at -30 deg")
    assert summary["safe_state"] == "returned and landed"
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    assert summary["actions"].count("right") == 6  # the orbit baseline: ask, move, ask, ...
    _check_frames_on_px4(summary)
    moves = [v for v in summary["visited"] if v["step"] >= 0]
    assert len(moves) == 6 and all(v["distance_m"] <= 1.5 for v in moves)
    _print_moves("PX4 without gimbal, orbit", summary)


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


class PX4Runner(Runner):
    """``curiosity fly --sitl --px4`` in a child process."""

    def __init__(self, out: Path, *flags: str) -> None:
        super().__init__("fly", "--sitl", "--px4", GCS_STREAM, *flags, "--out", str(out))
        self.out = out

    def wait_for_steps(self, steps: int, timeout_s: float = 240.0) -> None:
        """Until the flight saved its progress after ``steps`` steps (a bound, not a timing)."""
        self.wait_for("orbit begins", timeout_s=timeout_s)  # takeoff and transit
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (self.out / "resume.pt").exists() and _steps_done(self.out) >= steps:
                return
            time.sleep(0.2)
        raise AssertionError(f"fewer than {steps} steps in {timeout_s:g} s: {self.lines[-5:]}")

    def simulator_pid(self) -> int:
        """The ``curiosity sitl`` child: the camera and the operator, not the vehicle."""
        children = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text()
        for pid in map(int, children.split()):
            if b"sitl" in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0"):
                return pid
        raise AssertionError(f"no curiosity sitl among the runner's children {children}")


def _steps_done(out: Path) -> int:
    import torch

    try:
        return int(torch.load(out / "resume.pt", weights_only=True)["steps_done"])
    except (OSError, RuntimeError, EOFError):  # being replaced this very moment
        return 0


def _wait_landed_and_disarmed(timeout_s: float = 240.0) -> None:
    """From PX4's own telemetry: landed and disarmed within ``timeout_s`` (link-loss delay,
    return, descent: a bound)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(GCS_STREAM)
    try:
        deadline = time.monotonic() + timeout_s
        state = None
        while time.monotonic() < deadline:
            state = _px4_state(conn)
            if state == (False, mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND):
                return
        raise AssertionError(f"PX4 not landed and disarmed: {state}")
    finally:
        conn.close()


def _check_resumed(out: Path, answers_before: list[dict[str, Any]], steps: int) -> None:
    """``fly --resume`` finished the orbit: every step flown once, the earlier answers kept."""
    status, summary = _resume(out)
    assert status == 0, summary["faults"]
    assert summary["steps"] == steps and 1 <= summary["resumed_at"] < steps
    assert summary["safe_state"] == "returned and landed"
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    answers = read_jsonl(out / "annotations" / "answers.jsonl")
    assert answers[: len(answers_before)] == answers_before  # nothing accepted was lost
    # An answer that came during the step the fault cut short stays on disk; that step is
    # flown again, and its request asked again.
    assert len(answers) >= summary["accepted_replies"] >= len(answers_before)
    resumed = steps_per_entity(out / "flight-resumed-1.rrd")["/camera/image"]
    assert resumed == list(range(summary["resumed_at"], steps))
    _check_frames_on_px4(summary)


@pytest.mark.parametrize("px4", [False], indirect=True)
@pytest.mark.parametrize("how", ["SIGINT", "SIGKILL", "camera"])
def test_a_flight_cut_short_on_px4_lands_and_resumes(tmp_path: Path, px4: Any, how: str) -> None:
    """Ctrl-C: the runner brings PX4 home itself and exits 130. SIGKILL cannot be handled:
    PX4's data-link-loss failsafe, which the runner turned on before arming (PX4's SITL ships
    with it off), must bring the vehicle back. The camera stream dying (the simulator killed,
    PX4 flying on): the runner ends the orbit and lands, exit 5. Each time PX4's own
    telemetry ends landed and disarmed, the recording reads back, and ``--resume`` flies the
    rest of the orbit."""
    out = tmp_path / how
    steps = 6
    runner = PX4Runner(out, "--camera-pitch", "-30", "--steps", str(steps), "--policy", "orbit")
    try:
        runner.wait_for_steps(2)
        if how == "camera":
            os.kill(runner.simulator_pid(), signal.SIGKILL)
        else:
            runner.proc.send_signal(signal.Signals[how])
        status = runner.proc.wait(timeout=240)
    finally:
        if runner.proc.poll() is None:
            runner.proc.kill()
    assert status == {"SIGINT": 130, "SIGKILL": -signal.SIGKILL, "camera": 5}[how]
    assert not any("Traceback" in line for line in runner.lines)
    _wait_landed_and_disarmed()
    if how != "SIGKILL":  # the runner said how it ended
        summary = json.loads((out / "summary.json").read_text())
        assert summary["safe_state"] == "returned and landed", summary["faults"]
        if how == "camera":
            assert any("Camera" in f or "Stream" in f for f in summary["faults"])
        recorded = steps_per_entity(out / "flight.rrd")["/camera/image"]
        assert recorded == list(range(summary["steps"]))
    answers = read_jsonl(out / "annotations" / "answers.jsonl")
    assert answers, "the orbit baseline asks at its first step"
    if how == "SIGKILL":  # PX4 stays unarmable after its link-loss landing: power it up anew
        px4.power_cycle()
    _check_resumed(out, answers, steps)


@pytest.mark.parametrize("px4", [False], indirect=True)
def test_px4_battery_failsafe_ends_the_orbit_then_resume_completes_it(
    tmp_path: Path, px4: Any
) -> None:
    """SIH drains its battery to empty in 80 s of flight: PX4's critical-battery failsafe
    (COM_LOW_BAT_ACT 3, stock) takes the vehicle out of offboard mid-orbit. The runner must
    notice, leave PX4's return and landing alone (exit 7), and say why; with a fresh battery
    ``--resume`` flies the rest of the orbit."""
    _set_params(SIM_BAT_MIN_PCT=0.0, SIM_BAT_DRAIN=80.0)
    out = tmp_path / "battery"
    steps = 30
    status, summary = _fly(out, "--camera-pitch", "-30", "--steps", str(steps), "--policy", "orbit")
    assert status == 7, summary["faults"]
    assert 1 <= summary["steps"] < steps
    assert any(f.startswith("AutopilotTookOver") for f in summary["faults"])
    assert summary["safe_state"].startswith("landed by the autopilot"), summary["safe_state"]
    assert any("battery" in m.lower() for m in summary["autopilot_messages"])
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    answers = read_jsonl(out / "annotations" / "answers.jsonl")
    _set_params(SIM_BAT_MIN_PCT=50.0)  # SIH's floor back at 50 %, and a fresh battery:
    px4.power_cycle()  # PX4 stays unarmable on the drained one
    _check_resumed(out, answers, steps)
