"""The flight runner end to end: real MAVSDK, the SITL as a subprocess over UDP/HTTP, real brokers.

Each test flies ``curiosity fly --sitl``'s code path (the simulator started as
``python -m curiosity_cli sitl``) with the sim clock faster than the wall. One flight uses the
embedded broker (amqtt), the silent-operator flight a mosquitto subprocess.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import signal
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import cv2
import numpy as np
import pytest

from agent.idle import IdleConfig, LapGuard
from agent.policies import tracked
from agent.steps import LEFT, RIGHT
from curiosity_cli import build_parser, main
from flight.broker import MosquittoBroker
from flight.cli import fly_sitl, sitl_mission_config
from flight.mission import ABANDONED, Mission
from flight.resume import load_progress
from flight.vehicle_link import LinkConfig, LinkError, LinkLost, VehicleLink
from orbit.geometry import OrbitConfig
from tests.support.aio import run
from tests.support.data import read_jsonl, steps_per_entity
from tests.support.processes import Runner

ORBIT = OrbitConfig()


def _args(out: Path, *extra: str) -> Any:
    return build_parser().parse_args(["fly", "--sitl", "--out", str(out), *extra])


def _answers(out: Path) -> list[dict[str, Any]]:
    return read_jsonl(out / "annotations" / "answers.jsonl")


def _check_orbit(summary: dict[str, Any]) -> None:
    """Orbit points visited in order, on the ring, facing the subject."""
    visited = summary["visited"]
    assert visited[0]["step"] == -1 and visited[0]["view"] == 0
    moves = [a for a in summary["actions"] if a in ("left", "right")]
    assert len(visited) == 1 + len(moves)
    for before, after, move in zip(visited[:-1], visited[1:], moves, strict=True):
        assert after["view"] == ORBIT.neighbour(before["view"], 1 if move == "left" else -1)
    for v in visited:
        assert abs(v["radius_m"] - ORBIT.radius_m) <= 1.5, v
        assert abs(v["height_m"] - ORBIT.height_m) <= 1.5, v
        assert v["heading_error_deg"] <= 5.0, v


@pytest.mark.slow
def test_fly_sitl_embedded_broker(tmp_path: Path) -> None:
    out = tmp_path / "flight"
    args = _args(out, "--steps", "12", "--policy", "jump7", "--seed", "1", "--clock-rate", "8")
    summary = fly_sitl(args, "embedded")
    assert summary == json.loads((out / "summary.json").read_text())
    assert summary["camera_mount"] == "gimbal 1, driven by the runner"
    assert summary["orbit_moves"] == "arc"  # offboard setpoints along the ring
    assert summary["autopilot_fence"] == "inclusion circle of 300 m around home, uploaded"
    assert summary["steps"] == 12 and len(summary["actions"]) == 12
    # Every frame within 1.5 m of its view and 5 deg of the subject (the gate is 1 m; at 8x
    # a frame arrives up to 0.8 sim s after the pose is read).
    assert len(summary["framed"]) == 13
    assert all(f["distance_m"] <= 1.5 and f["heading_error_deg"] <= 5.0 for f in summary["framed"])
    assert summary["faults"] == []
    assert summary["requests"] == summary["interactions"] == summary["actions"].count("request")
    assert summary["interactions"] >= 1
    answers = _answers(out)
    assert len(answers) == summary["accepted_replies"] == summary["interactions"]
    assert len(list((out / "annotations" / "images").iterdir())) == len(answers)
    # The operator labelled the camera's native 256 px frame; the trainee got its 128 px view.
    for a in answers:
        assert (a["width"], a["height"], a["trainee_size"]) == (256, 256, 128), a
        stored = cv2.imread(str(out / "annotations" / a["file_name"]))
        assert stored is not None and stored.shape == (256, 256, 3)
        if a["box"] is not None:
            np.testing.assert_allclose(a["trainee_box"], np.array(a["box"]) / 2, atol=1e-3)
    assert summary["safe_state"] == "returned and landed"
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    _check_orbit(summary)
    # The observation's coverage counts every view trained with a box, and only visited ones.
    boxed = {ORBIT.view_index(a["azimuth_deg"]) for a in answers if a["box"] is not None}
    assert boxed and boxed <= set(summary["boxed_views"])
    assert set(summary["boxed_views"]) <= {v["view"] for v in summary["visited"]}
    assert summary["training_rounds"] >= 1 and len(summary["ap"]) >= 2
    for phase in ("decision", "tracker", "frame_grab", "logging", "moving", "training"):
        assert summary["timings"][phase]["count"] >= 1, phase
    steps = steps_per_entity(out / "flight.rrd")
    for entity in (
        "/camera/image",
        "/camera/image/truth",
        "/camera/image/track",
        "/camera/image/detections",
        "/world/vehicle",
        "/metrics/interactions",
    ):
        assert steps[entity] == list(range(12)), entity
    assert "/metrics/ap" in steps


@pytest.mark.slow
@pytest.mark.skipif(not MosquittoBroker.available(), reason="mosquitto not installed")
def test_silent_operator_times_out_and_mission_continues(tmp_path: Path) -> None:
    out = tmp_path / "silent"
    args = _args(
        out,
        "--steps",
        "3",
        "--policy",
        "jump7",
        "--clock-rate",
        "8",
        "--sitl-operator-silent",
        "--operator-timeout",
        "1.0",
    )
    summary = fly_sitl(args, "mosquitto")
    assert summary["actions"][0] == "request" and summary["steps"] == 3
    assert summary["requests"] == summary["interactions"] == 1
    assert summary["accepted_replies"] == 0 and _answers(out) == []
    assert any("operator timeout" in f for f in summary["faults"])
    assert summary["safe_state"] == "returned and landed"
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    _check_orbit(summary)


@pytest.mark.slow
def test_geofence_refuses_before_arming(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "fence"
    status = main(
        [
            "fly",
            "--sitl",
            "--clock-rate",
            "8",
            "--max-radius",
            "100",
            "--steps",
            "2",
            "--out",
            str(out),
        ]
    )
    assert status == 3
    assert "geofence" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["actions"] == [] and summary["visited"] == []
    assert summary["safe_state"] == "on ground"
    assert summary["final"]["armed"] is False
    assert any("GeofenceError" in f for f in summary["faults"])


@pytest.mark.slow
def test_sitl_killed_mid_mission_ends_safely(tmp_path: Path, start_sitl: Any) -> None:
    out = tmp_path / "killed"
    sitl = start_sitl(seed=2, clock_rate=8.0, space_out=out / "space")
    args = _args(out, "--steps", "30", "--policy", "orbit")
    config = sitl_mission_config(
        args,
        sitl.info,
        frame_timeout_s=2.0,
        link=LinkConfig(command_timeout_s=1.0, link_timeout_s=1.5),
    )
    mission = Mission(config)

    async def fly_and_kill() -> None:
        async def killer() -> None:
            while mission.completed_steps < 3:
                await asyncio.sleep(0.05)
            sitl.kill()

        kill = asyncio.create_task(killer())
        try:
            await asyncio.wait_for(mission.run(), 60.0)
        finally:
            kill.cancel()

    with pytest.raises(LinkError):  # the link's loss, not the camera timeout it causes
        asyncio.run(fly_and_kill())
    summary = json.loads((out / "summary.json").read_text())
    assert 3 <= summary["steps"] < 30
    assert summary["faults"] and summary["safe_state"].startswith("failsafe")
    steps = steps_per_entity(out / "flight.rrd")
    assert steps["/camera/image"] == list(range(summary["steps"]))
    assert not math.isnan(summary["visited"][-1]["radius_m"])


@pytest.mark.slow
def test_telemetry_stops_mid_mission_detected_and_ends_safely(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, demo_broker: Any, start_sitl: Any
) -> None:
    """The SITL freezes (SIGSTOP) while the vehicle flies to a view: no telemetry, process alive.

    The runner must notice within about ``link_timeout_s``, record LinkLost, attempt a safe state
    and stop; the SITL is resumed (SIGCONT) once the loss is noticed. The recording and the
    annotations up to then stay intact.
    """
    out = tmp_path / "frozen"
    link_timeout_s = 1.5
    waiting = asyncio.Event()
    until = VehicleLink.wait_until

    async def spy(self: VehicleLink, pred: Any, timeout: float, what: str) -> None:
        if what.startswith("arrival") and mission.completed_steps >= 3:
            waiting.set()  # the goto was acknowledged: freeze during the wait for arrival
        await until(self, pred, timeout, what)

    fresh_pose = VehicleLink.fresh_pose
    detected_at: list[float] = []

    def fresh_spy(self: VehicleLink) -> Any:
        try:
            return fresh_pose(self)
        except LinkLost:
            detected_at.append(time.monotonic())
            raise

    monkeypatch.setattr(VehicleLink, "wait_until", spy)
    monkeypatch.setattr(VehicleLink, "fresh_pose", fresh_spy)
    broker = demo_broker
    sitl = start_sitl(
        seed=1,
        clock_rate=8.0,
        mqtt=(broker.host, broker.port),
        mission_id="frozen",
        space_out=out / "space",
    )
    info = sitl.info
    args = _args(out, "--steps", "30", "--policy", "jump7", "--mission-id", "frozen")
    args.mqtt = (broker.host, broker.port)
    config = sitl_mission_config(
        args,
        info,
        frame_timeout_s=5.0,
        link=LinkConfig(command_timeout_s=1.0, link_timeout_s=link_timeout_s),
    )
    mission = Mission(config)
    frozen_at: list[float] = []

    async def fly_and_freeze() -> None:
        async def freezer() -> None:
            await waiting.wait()
            sitl.proc.send_signal(signal.SIGSTOP)
            frozen_at.append(time.monotonic())
            try:
                while not detected_at:  # the runner noticed: let the vehicle go on
                    await asyncio.sleep(0.02)
            finally:
                sitl.proc.send_signal(signal.SIGCONT)

        freeze = asyncio.create_task(freezer())
        try:
            await asyncio.wait_for(mission.run(), 60.0)
        finally:
            await asyncio.wait([freeze], timeout=1.0)
            freeze.cancel()

    try:
        with pytest.raises(LinkLost):
            asyncio.run(fly_and_freeze())
    finally:
        if sitl.proc.poll() is None:
            sitl.proc.send_signal(signal.SIGCONT)
    assert sitl.proc.poll() is None, "the frozen SITL should have stayed alive"
    assert frozen_at and detected_at
    assert detected_at[0] - frozen_at[0] <= link_timeout_s + 1.5
    summary = json.loads((out / "summary.json").read_text())
    assert 3 <= summary["steps"] < 30
    assert any(f.startswith("LinkLost: no telemetry") for f in summary["faults"]), summary["faults"]
    # Either the runner left it to the vehicle's failsafe, or telemetry was back (SIGCONT) by
    # the time it tried to make safe and it brought the vehicle home itself.
    if summary["safe_state"] == "returned and landed":
        assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    else:
        assert summary["safe_state"].startswith("failsafe (link lost"), summary["safe_state"]
    steps = steps_per_entity(out / "flight.rrd")
    assert steps["/camera/image"] == list(range(summary["steps"]))
    answers = _answers(out)
    assert summary["accepted_replies"] >= 1 and len(answers) == summary["accepted_replies"]
    assert len(list((out / "annotations" / "images").iterdir())) == len(answers)


def fly_runner(out: Path, clock_rate: float = 8.0, policy: str = "orbit") -> Runner:
    """``curiosity fly --sitl`` of 30 steps (of the orbit policy) in a child process."""
    flags = ["--clock-rate", str(clock_rate), "--steps", "30", "--policy", policy]
    return Runner("fly", "--sitl", *flags, "--out", str(out))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("signals", "status", "safe_state"),
    [
        (["SIGINT"], 130, "returned and landed"),
        (["SIGTERM"], 143, "returned and landed"),
        (["SIGHUP", "SIGINT"], 129, "returned and landed"),  # the second is refused
        (["SIGINT", "SIGTERM", "SIGINT"], 130, ABANDONED),  # the third forces the exit
    ],
)
def test_every_interrupt_ends_the_flight_safely_and_truthfully(
    tmp_path: Path, signals: list[str], status: int, safe_state: str
) -> None:
    out = tmp_path / "interrupted"
    # Real time when the third signal must find the vehicle still on its way home.
    runner = fly_runner(out, clock_rate=1.0 if len(signals) > 2 else 8.0)
    try:
        runner.wait_for("orbit begins")
        time.sleep(1.5)
        runner.proc.send_signal(signal.Signals[signals[0]])
        if len(signals) > 1:
            runner.wait_for("bringing the vehicle home")
            runner.proc.send_signal(signal.Signals[signals[1]])
        if len(signals) > 2:
            runner.wait_for("once more leaves it")
            runner.proc.send_signal(signal.Signals[signals[2]])
        assert runner.proc.wait(timeout=60.0) == status
    finally:
        if runner.proc.poll() is None:
            runner.proc.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert 1 <= summary["steps"] < 30
    assert summary["signals"] == signals
    assert summary["safe_state"] == safe_state
    if safe_state == "returned and landed":
        assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    else:
        assert summary["final"]["armed"] is True  # in the air, on its own failsafe
    assert not any("Traceback" in line for line in runner.lines)
    steps = steps_per_entity(out / "flight.rrd")  # the recording is closed and readable
    assert steps["/camera/image"] == list(range(summary["steps"]))
    assert _processes_naming(out / "space") == []  # the simulator did not outlive the runner


@pytest.mark.slow
def test_the_simulator_dies_with_a_killed_runner(tmp_path: Path) -> None:
    """SIGKILL cannot be handled: the children must not outlive the runner all the same."""
    out = tmp_path / "killed"
    runner = fly_runner(out, clock_rate=8.0)
    try:
        runner.wait_for("orbit begins")
        children = _processes_naming(out / "space")
        assert children, "the simulator was not found running"
        runner.proc.kill()
        assert runner.proc.wait(timeout=10.0) == -signal.SIGKILL
        deadline = time.monotonic() + 15.0  # a bound: the simulator stops on SIGTERM
        while _processes_naming(out / "space") and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        if runner.proc.poll() is None:
            runner.proc.kill()
    assert _processes_naming(out / "space") == []


def _processes_naming(path: Path) -> list[int]:
    """Pids of the processes whose command line names ``path``."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if str(path) in cmdline.read_bytes().decode(errors="replace"):
                found.append(int(cmdline.parent.name))
        except OSError:
            continue
    return found


@pytest.mark.slow
def test_hostile_replies_are_rejected_never_trained_on(tmp_path: Path) -> None:
    out = tmp_path / "hostile"
    # Sent before the real reply: the channel must survive each and still take the answer.
    bad = "bad_json,nan,outside,unknown_id,negative_size,deep_nesting,long_number,huge_number"
    bad += ",duplicate"
    args = _args(
        out,
        "--steps",
        "2",
        "--policy",
        "jump7",
        "--clock-rate",
        "8",
        "--sitl-operator-hostile",
        bad,
    )
    summary = fly_sitl(args, "embedded")
    assert summary["requests"] == summary["interactions"] == 1
    assert summary["accepted_replies"] == 1 and len(_answers(out)) == 1
    assert len(summary["rejected_replies"]) >= 8
    assert summary["safe_state"] == "returned and landed"


class Dither:
    """Left, right, left, right: the agent's end-of-episode pattern, with nothing tracked."""

    name = "dither"

    def __init__(self) -> None:
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.k = 0

    def act(self, observation: Any) -> int:
        self.k += 1
        assert not tracked(observation)  # no ask, so never a track
        return LEFT if self.k % 2 else RIGHT


@pytest.mark.slow
def test_an_idle_policy_ends_the_orbit_early_and_lands(tmp_path: Path, start_sitl: Any) -> None:
    out = tmp_path / "idle"
    sitl = start_sitl(seed=3, clock_rate=8.0, space_out=out / "space")
    # the rule is on by default for the agent only; this flight names the agent's count
    orbit = sitl_mission_config(_args(out, "--policy", "orbit"), sitl.info)
    assert Mission(orbit).idle_config.moves == 0
    agent = sitl_mission_config(_args(out, "--policy", "agent"), sitl.info)
    assert Mission(agent).idle_config == IdleConfig()
    assert Mission(agent).policy.guard == LapGuard()
    guarded = _args(out, "--policy", "agent", "--lap-moves", "5", "--lap-confidence", "0.5")
    assert Mission(sitl_mission_config(guarded, sitl.info)).policy.guard == LapGuard(5, 0.5)
    moves = IdleConfig().moves
    args = _args(out, "--steps", "30", "--stop-when-idle", str(moves))
    mission = Mission(sitl_mission_config(args, sitl.info))
    mission.policy = Dither()
    summary = run(mission.run(), 90.0)
    assert summary["idle_at"] == moves - 1 and summary["steps"] == moves
    assert summary["actions"] == ["left", "right"] * (moves // 2)
    assert summary["training_rounds"] == 0 and summary["faults"] == []
    assert summary["safe_state"] == "returned and landed"
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    _check_orbit(summary)
    assert steps_per_entity(out / "flight.rrd")["/camera/image"] == list(range(moves))


def test_a_stop_when_idle_count_of_one_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    with pytest.raises(SystemExit):
        main(["fly", "--sitl", "--stop-when-idle", "1", "--out", str(tmp_path)])
    assert "--stop-when-idle: moves must be 0 (never idle) or at least 2" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything started


@pytest.mark.slow
def test_a_dead_camera_or_broker_is_found_before_arming(tmp_path: Path, start_sitl: Any) -> None:
    """Pre-flight: the camera must stream and the broker answer before the vehicle arms;
    each failure has its own exit status (5 camera, 6 operator channel) and no traceback."""
    from flight.broker import free_port

    sitl = start_sitl(seed=3, clock_rate=8.0)
    info = sitl.info
    base = ["fly", "--connect", info["mavlink"], "--subject", ",".join(map(str, info["subject"]))]
    dead_camera = f"http://127.0.0.1:{free_port()}/stream.mjpg"
    for out, flags, status in (
        (tmp_path / "camera", ["--camera", dead_camera, "--frame-timeout", "1.5"], 5),
        (tmp_path / "broker", ["--camera", info["camera"], "--mqtt", f":{free_port()}"], 6),
    ):
        assert main([*base, *flags, "--out", str(out)]) == status
        summary = json.loads((out / "summary.json").read_text())
        assert summary["steps"] == 0 and summary["visited"] == []
        assert summary["safe_state"] in ("not flown", "on ground")
        assert summary["final"] in (None, {"armed": False, "landed": "ON_GROUND"})


@pytest.mark.slow
def test_without_an_operator_channel_fly_says_so_and_flies(
    tmp_path: Path, start_sitl: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """--mqtt is optional: without it the flight warns at the start that nobody will answer,
    counts each request as unanswered, and lands as usual."""
    sitl = start_sitl(seed=3, clock_rate=8.0)
    info = sitl.info
    out = tmp_path / "alone"
    flags = ["--connect", info["mavlink"], "--subject", ",".join(map(str, info["subject"]))]
    flags += ["--camera", info["camera"], "--steps", "2", "--policy", "jump7"]
    with caplog.at_level("WARNING"):
        assert main(["fly", *flags, "--out", str(out)]) == 0
    assert "every request will go unanswered" in caplog.text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["requests"] >= 1 and summary["accepted_replies"] == 0
    assert any("request without an operator channel" in f for f in summary["faults"])
    assert summary["safe_state"] == "returned and landed"


class StallingRelay:
    """A TCP relay in front of the simulator's camera that stops passing bytes on demand and
    keeps the connection open: a camera that stalls, not one that hangs up."""

    def __init__(self, upstream: str) -> None:
        parts = urlsplit(upstream)
        self.upstream = (parts.hostname or "127.0.0.1", parts.port or 80)
        self.stalled = threading.Event()
        self.server = socket.create_server(("127.0.0.1", 0))
        self.url = upstream.replace(parts.netloc, f"127.0.0.1:{self.server.getsockname()[1]}")
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        with contextlib.suppress(OSError):
            while True:
                client, _ = self.server.accept()
                threading.Thread(target=self._relay, args=(client,), daemon=True).start()

    def _relay(self, client: socket.socket) -> None:
        with client, socket.create_connection(self.upstream, timeout=5) as up:
            client.settimeout(5)
            up.sendall(client.recv(65536))  # the HTTP request
            with contextlib.suppress(OSError):
                while not self.stalled.is_set():
                    data = up.recv(65536)
                    if not data:
                        return
                    client.sendall(data)
            self.stalled.wait()
            time.sleep(30)  # silent, open: the runner's frame timeout must notice

    def close(self) -> None:
        self.server.close()


@pytest.mark.slow
def test_a_camera_that_stalls_mid_orbit_ends_it_with_status_5_and_lands(
    tmp_path: Path, start_sitl: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """Frames stop mid-orbit (the link stays up): after --frame-timeout of grace the orbit
    ends with the camera's exit status, the vehicle comes home, and the summary says why."""
    sitl = start_sitl(seed=3, clock_rate=8.0)
    info = sitl.info
    relay = StallingRelay(info["camera"])
    out = tmp_path / "stalled"
    flags = ["--connect", info["mavlink"], "--subject", ",".join(map(str, info["subject"]))]
    flags += ["--camera", relay.url, "--steps", "30", "--policy", "orbit", "--frame-timeout", "1.5"]
    try:
        with caplog.at_level("INFO"), ThreadPoolExecutor(1) as pool:
            flight = pool.submit(main, ["fly", *flags, "--out", str(out)])
            deadline = time.monotonic() + 60  # a bound, not a timing
            while "orbit begins" not in caplog.text and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(2.0)  # a few steps into the orbit
            relay.stalled.set()
            assert flight.result(timeout=90) == 5
    finally:
        relay.close()
    summary = json.loads((out / "summary.json").read_text())
    assert 1 <= summary["steps"] < 30
    assert any("CameraTimeout" in f or "camera" in f for f in summary["faults"])
    assert summary["safe_state"] == "returned and landed"
    assert summary["final"] == {"armed": False, "landed": "ON_GROUND"}
    assert "Traceback" not in caplog.text
    steps = steps_per_entity(out / "flight.rrd")  # closed and readable
    assert steps["/camera/image"] == list(range(summary["steps"]))


@pytest.mark.slow
def test_a_vehicle_without_a_gimbal_flies_with_a_fixed_camera_or_is_refused(
    tmp_path: Path, start_sitl: Any, capsys: pytest.CaptureFixture
) -> None:
    """Like PX4's stock airframe, this simulated vehicle has no gimbal manager and answers no
    gimbal command: without --camera-pitch the runner finds that out before arming (exit 3,
    one line); with it, the orbit is flown pointing with yaw alone and the summary says so."""
    sitl = start_sitl(seed=3, clock_rate=8.0, fixed_camera_pitch_deg=-30.0)
    info = sitl.info
    base = ["fly", "--connect", info["mavlink"], "--subject", ",".join(map(str, info["subject"]))]
    base += ["--camera", info["camera"], "--steps", "2", "--policy", "jump7"]
    assert main([*base, "--out", str(tmp_path / "refused")]) == 3
    out = capsys.readouterr().out
    assert "no gimbal manager answered" in out and "--camera-pitch" in out
    refused = json.loads((tmp_path / "refused" / "summary.json").read_text())
    assert refused["steps"] == 0 and refused["safe_state"] in ("not flown", "on ground")
    assert refused["final"] in (None, {"armed": False, "landed": "ON_GROUND"})

    fixed = tmp_path / "fixed"
    assert main([*base, "--camera-pitch", "-30", "--out", str(fixed)]) == 0
    summary = json.loads((fixed / "summary.json").read_text())
    assert summary["camera_mount"].startswith("fixed camera at -30 deg")
    assert summary["steps"] == 2 and summary["safe_state"] == "returned and landed"
    _check_orbit(summary)  # yaw alone still faces the subject at every orbit point


@pytest.mark.slow
def test_an_interrupted_flight_resumes_where_it_stopped(tmp_path: Path) -> None:
    """Ctrl-C after a few steps, then ``fly --resume DIR``: the same options (from
    mission.json), the trainee and the clock from resume.pt, the answers kept and appended to,
    the rest of the steps flown, both recordings readable."""
    out = tmp_path / "resumed"
    # jump 3 asks every fourth step, so the resumed part asks too (orbit asks only when its
    # track fails, which a checked NanoTrack track may not do for the rest of the flight)
    runner = fly_runner(out, policy="jump3")  # 30 steps at 8x
    try:
        runner.wait_for("orbit begins")
        deadline = time.monotonic() + 60.0
        while not (out / "resume.pt").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        runner.proc.send_signal(signal.SIGINT)
        assert runner.proc.wait(timeout=60.0) == 130
    finally:
        if runner.proc.poll() is None:
            runner.proc.kill()
    first = json.loads((out / "summary.json").read_text())
    answers = _answers(out)
    assert 1 <= first["steps"] < 30 and answers
    # The APs of the completed steps; the summary may hold one more, of the step the signal
    # cut short, which the resumed flight flies again.
    progress = load_progress(out)
    saved_ap = progress["ap"]
    assert first["ap"][: len(saved_ap)] == saved_ap and len(first["ap"]) - len(saved_ap) <= 1
    # The asked views (the agent's asked input) come back too: those of the answers saved.
    answered = {ORBIT.view_index(a["azimuth_deg"]) for a in answers}
    assert progress["asked"] and set(progress["asked"]) <= answered
    assert main(["fly", "--resume", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumed_at"] == first["steps"] and summary["steps"] == 30
    assert summary["actions"][: first["steps"]] == first["actions"][: first["steps"]]
    assert summary["requests"] == summary["actions"].count("request")
    assert summary["safe_state"] == "returned and landed"
    resumed_answers = _answers(out)
    assert resumed_answers[: len(answers)] == answers  # nothing accepted was lost
    assert set(progress["asked"]) <= set(summary["asked_views"])
    answered = {ORBIT.view_index(a["azimuth_deg"]) for a in resumed_answers}
    assert set(summary["asked_views"]) == answered
    assert len(resumed_answers) == summary["accepted_replies"] > len(answers)
    assert steps_per_entity(out / "flight.rrd")["/camera/image"] == list(range(first["steps"]))
    resumed = steps_per_entity(out / "flight-resumed-1.rrd")["/camera/image"]
    assert resumed == list(range(first["steps"], 30))
    # The trainee went on learning: AP after the resume does not restart from the base model.
    assert saved_ap and summary["ap"][: len(saved_ap)] == saved_ap
    with pytest.raises(SystemExit) as done:  # all 30 flown: nothing left to resume
        main(["fly", "--resume", str(out)])
    assert done.value.code == 2
