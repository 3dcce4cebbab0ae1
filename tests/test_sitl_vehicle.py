"""The simulated vehicle: kinematic bounds, PX4-like modes, and MAVLink as MAVSDK 4.1 speaks it.

Kinematic tests step the vehicle by hand; MAVLink tests run the real endpoint on loopback with
random ports (so tests can run in parallel) and a clock 8x faster than the wall, against either
the real MAVSDK client or a bare pymavlink ground station (to stop heartbeats at will).
"""

from __future__ import annotations

import asyncio
import logging
import math
import socket
import time
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.mavlink_vehicle import MavlinkVehicle
from sitl.vehicle import FlightMode, KinematicVehicle, LandedState, VehicleConfig
from tests.support.aio import run

log = logging.getLogger(__name__)
T = TypeVar("T")
DT = 0.02
ACCEPTED, DENIED, UNSUPPORTED = (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED,
                                 mavlink.MAV_RESULT_UNSUPPORTED)  # fmt: skip
EPS = 1e-9


def fly(v: KinematicVehicle, seconds: float) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Step ``v`` for ``seconds`` and record (position, velocity, yaw) after every step."""
    out = []
    for _ in range(round(seconds / DT)):
        v.step(DT)
        out.append((v.pos.copy(), v.vel.copy(), v.yaw_deg))
    return out


def point(cfg: VehicleConfig, east: float, north: float, up: float) -> tuple[float, float, float]:
    """Geodetic coordinates (lat, lon, alt AMSL) of an ENU offset from home."""
    return cfg.geodetic(np.array([east, north, up]))


# --- kinematics ---


def test_flight_stays_within_bounds_and_arrives_without_overshoot() -> None:
    cfg = VehicleConfig()
    v = KinematicVehicle(cfg)
    assert v.arm() and v.takeoff()
    track = fly(v, 12.0)
    assert v.mode == FlightMode.HOLD and v.landed == LandedState.IN_AIR
    assert v.pos == pytest.approx([0.0, 0.0, cfg.takeoff_alt_m], abs=1e-6)
    goal = np.array([30.0, 40.0, 15.0])  # 50 m away and 5 m up
    assert v.goto(*point(cfg, *goal), yaw_deg=200.0)
    leg = fly(v, 25.0)
    assert v.pos == pytest.approx(goal, abs=1e-6) and v.yaw_deg == pytest.approx(200.0)
    assert cfg.enu(*cfg.geodetic(v.pos)) == pytest.approx(goal, abs=1e-6)  # pymap3d round trip
    along = np.array([p[:2] @ goal[:2] / 50.0 for p, _, _ in leg])
    assert along.max() <= 50.0 + 1e-6  # never past the goal
    assert np.all(np.diff(along) >= -1e-9)  # and never backing up to it
    assert v.land()
    track += leg + fly(v, 15.0)
    assert not v.armed and v.landed == LandedState.ON_GROUND and v.pos[2] == 0.0
    vel = np.array([t[1] for t in track])
    acc = np.diff(vel, axis=0) / DT
    yaw_rate = np.abs((np.diff([t[2] for t in track]) + 180.0) % 360.0 - 180.0) / DT
    assert np.linalg.norm(vel[:, :2], axis=1).max() <= cfg.max_speed_m_s + EPS
    assert vel[:, 2].max() <= cfg.max_climb_m_s + EPS
    assert vel[:, 2].min() >= -cfg.max_descent_m_s - EPS
    assert np.linalg.norm(acc[:, :2], axis=1).max() <= cfg.max_accel_m_s2 + 1e-6
    assert np.abs(acc[:, 2]).max() <= cfg.max_accel_m_s2 + 1e-6
    assert yaw_rate.max() <= cfg.max_yaw_rate_deg_s + 1e-6
    assert np.linalg.norm(vel[:, :2], axis=1).max() == pytest.approx(cfg.max_speed_m_s)


def test_yaw_and_gimbal_turn_the_short_way_at_bounded_rate() -> None:
    cfg = VehicleConfig()
    v = KinematicVehicle(cfg)
    v.arm(), v.takeoff(), fly(v, 12.0)
    v.goto(math.nan, math.nan, math.nan, yaw_deg=300.0)  # NaN: stay put, only turn
    v.set_gimbal(pitch_deg=-120.0, yaw_deg=30.0)  # pitch beyond the mechanical limit
    yaws = [t[2] for t in fly(v, 0.5)]
    assert all(
        y == pytest.approx((-cfg.max_yaw_rate_deg_s * DT * (i + 1)) % 360.0)
        for i, y in enumerate(yaws)
    )
    fly(v, 2.0)
    pose = v.pose()
    assert pose.yaw_deg == pytest.approx(300.0) and pose.enu_m == pytest.approx(
        (0, 0, 10), abs=1e-6
    )
    assert pose.gimbal_pitch_deg == cfg.gimbal_pitch_range_deg[0] and pose.gimbal_yaw_deg == 30.0
    assert pose.camera_heading_deg == pytest.approx(330.0)


def test_refusals_and_auto_disarm() -> None:
    cfg = VehicleConfig()
    v = KinematicVehicle(cfg)
    assert not v.takeoff() and not v.goto(*point(cfg, 10, 0, 10)) and not v.land()
    assert v.arm() and not v.goto(*point(cfg, 10, 0, 10))  # armed but on the ground
    assert v.takeoff(4.0)
    fly(v, 6.0)
    assert v.pose().rel_alt_m == pytest.approx(4.0, abs=1e-3)
    assert not v.disarm() and v.armed  # refused in the air
    assert v.land()
    fly(v, 5.0)
    assert v.landed == LandedState.ON_GROUND and v.armed  # landed, not yet disarmed
    fly(v, cfg.disarm_after_land_s)
    assert not v.armed


def test_lost_link_holds_then_returns_and_lands_at_home() -> None:
    cfg = VehicleConfig(failsafe_rtl_after_s=3.0, rtl_altitude_m=15.0)
    v = KinematicVehicle(cfg)
    v.arm(), v.takeoff(), fly(v, 12.0)
    v.goto(*point(cfg, 60.0, 0.0, 10.0))
    fly(v, 5.0)
    moving = v.vel.copy()
    v.set_gcs_link(False)
    assert v.mode == FlightMode.HOLD
    fly(v, 2.9)
    assert v.mode == FlightMode.HOLD and np.linalg.norm(v.vel) < np.linalg.norm(moving)
    track = fly(v, 0.2)
    assert v.mode == FlightMode.RTL
    track += fly(v, 60.0)
    assert max(p[2] for p, _, _ in track) == pytest.approx(cfg.rtl_altitude_m, abs=1e-3)
    assert not v.armed and v.landed == LandedState.ON_GROUND
    assert v.pos == pytest.approx([0.0, 0.0, 0.0], abs=1e-3)


def test_orbit_circles_the_centre_facing_it() -> None:
    cfg = VehicleConfig()
    v = KinematicVehicle(cfg)
    v.arm(), v.takeoff(), fly(v, 12.0)
    centre = np.array([0.0, 30.0])
    assert v.orbit(*point(cfg, *centre, 0.0)[:2], point(cfg, 0, 30, 12)[2], radius_m=20.0)
    fly(v, 30.0)
    track = fly(v, 20.0)
    for p, vel, yaw in track:
        assert np.linalg.norm(p[:2] - centre) == pytest.approx(20.0, abs=0.6)
        bearing = math.degrees(math.atan2(*(centre - p[:2]))) % 360.0
        assert abs((yaw - bearing + 180.0) % 360.0 - 180.0) < 3.0
        assert np.linalg.norm(vel[:2]) <= cfg.max_speed_m_s + EPS
    angle = [math.atan2(p[1] - centre[1], p[0] - centre[0]) for p, _, _ in track]
    assert np.all(((np.diff(angle) + math.pi) % (2 * math.pi) - math.pi) < 0)  # clockwise
    assert track[-1][0][2] == pytest.approx(12.0, abs=1e-3)


def test_offboard_follows_its_setpoints_and_needs_one_first() -> None:
    cfg = VehicleConfig()
    v = KinematicVehicle(cfg)
    v.arm(), v.takeoff(), fly(v, 12.0)
    assert not v.offboard() and v.mode == FlightMode.HOLD  # no setpoint yet: refused
    target = np.array([20.0, 5.0, 15.0])
    v.set_offboard_setpoint(target, np.zeros(3), 90.0)
    assert v.offboard() and v.mode == FlightMode.OFFBOARD
    track = fly(v, 20.0)
    for _, vel, _ in track:
        assert np.linalg.norm(vel[:2]) <= cfg.max_speed_m_s + EPS
        assert -cfg.max_descent_m_s - EPS <= vel[2] <= cfg.max_climb_m_s + EPS
    assert track[-1][0] == pytest.approx(target, abs=0.02)
    assert track[-1][2] == pytest.approx(90.0, abs=0.1)
    v.set_offboard_setpoint(target + np.array([10.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]))
    fly(v, 1.0)
    assert v.pose().vel_enu_m_s[0] > 1.0
    assert v.hold() and v.mode == FlightMode.HOLD  # leaving offboard brakes and holds
    fly(v, 10.0)
    held = v.pose().enu_m
    fly(v, 5.0)
    assert v.pose().enu_m == pytest.approx(held, abs=1e-6)


# --- MAVLink with a bare pymavlink ground station ---


class RawGcs:
    """A minimal ground station on the port the vehicle sends to, heartbeats under test control."""

    def __init__(self, mv: MavlinkVehicle) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", mv.ports[1]))
        self.sock.settimeout(0.05)
        self.vehicle = ("127.0.0.1", mv.ports[0])
        self.mav = mavlink.MAVLink(self, 245, 190)
        self.heartbeats, self._last_beat = True, 0.0

    def write(self, data: bytes) -> None:
        self.sock.sendto(data, self.vehicle)

    def pump(self, until: Callable[[Any], bool] = lambda m: False, timeout: float = 2.0) -> Any:
        """Receive (beating the heart at 5 Hz if enabled) until a message satisfies ``until``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.heartbeats and time.monotonic() - self._last_beat > 0.2:
                self._last_beat = time.monotonic()
                self.mav.heartbeat_send(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
                )
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            for msg in self.mav.parse_buffer(data) or ():
                if until(msg):
                    return msg
        return None

    def command(
        self,
        cmd: int,
        *params: float,
        x: int | None = None,
        y: int = 0,
        frame: int = mavlink.MAV_FRAME_GLOBAL,
    ) -> int:
        """Send COMMAND_LONG (or COMMAND_INT when ``x`` is given); return the ack's result."""
        p = [*params, *[math.nan] * (7 - len(params))]
        if x is None:
            self.mav.command_long_send(1, 1, cmd, 0, *p)
        else:
            self.mav.command_int_send(1, 1, frame, cmd, 0, 0, *p[:4], x, y, p[6])
        ack = self.pump(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 2.0)
        assert ack is not None, f"no ack for command {cmd}"
        return int(ack.result)


@contextmanager
def raw_link(cfg: VehicleConfig) -> Iterator[tuple[MavlinkVehicle, RawGcs]]:
    """A running vehicle and a bare ground station that has heard its first heartbeat."""
    with MavlinkVehicle(cfg) as mv:
        gcs = RawGcs(mv)
        try:
            hb = gcs.pump(lambda m: m.get_type() == "HEARTBEAT", 2.0)
            assert (
                hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
            )
            yield mv, gcs
        finally:
            gcs.sock.close()


def wait_pose(mv: MavlinkVehicle, gcs: RawGcs, pred: Callable[[Any], bool], timeout: float) -> Any:
    """Pump the ground station until the vehicle's pose satisfies ``pred``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred(pose := mv.pose()):
            return pose
        gcs.pump(timeout=0.02)
    raise AssertionError(f"pose never matched; last {mv.pose()}")


def test_commands_are_acked_and_bad_ones_refused() -> None:
    cfg = VehicleConfig(clock_rate=8.0)
    arm, takeoff, set_mode = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_TAKEOFF,
                              mavlink.MAV_CMD_DO_SET_MODE)  # fmt: skip
    with raw_link(cfg) as (mv, gcs):
        gcs.write(b"\xfd\x09garbage that is not MAVLink\x00\xff" * 3)  # must not kill the loop
        gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 6.0, mavlink.MAV_PARAM_TYPE_REAL32)
        echo = gcs.pump(lambda m: m.get_type() == "PARAM_VALUE", 2.0)
        assert echo.param_id == "MIS_TAKEOFF_ALT" and echo.param_value == 6.0
        gcs.mav.param_request_read_send(1, 1, b"RTL_RETURN_ALT", -1)
        echo = gcs.pump(lambda m: m.get_type() == "PARAM_VALUE", 2.0)
        assert echo.param_id == "RTL_RETURN_ALT" and echo.param_value == cfg.rtl_altitude_m
        assert gcs.command(takeoff) == DENIED  # disarmed
        assert gcs.command(arm, 5.0) == DENIED  # malformed
        assert gcs.command(arm, 1.0) == ACCEPTED
        assert gcs.command(takeoff) == ACCEPTED  # NaN altitude: MIS_TAKEOFF_ALT
        assert gcs.command(31000) == UNSUPPORTED  # MAV_CMD_USER_1
        assert gcs.command(set_mode, 1.0, 4.0, 4.0) == DENIED  # Mission: not flown here
        reposition = mavlink.MAV_CMD_DO_REPOSITION
        assert gcs.command(reposition, x=0, frame=mavlink.MAV_FRAME_LOCAL_NED) == DENIED
        assert gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999.0) == UNSUPPORTED
        pose = wait_pose(mv, gcs, lambda p: p.mode == FlightMode.HOLD, 5.0)
        assert pose.rel_alt_m == pytest.approx(6.0, abs=0.2) and pose.armed
        assert gcs.command(arm, 0.0) == DENIED  # disarm in the air
        lat, lon, _ = point(cfg, 0.0, 8.0, 6.0)
        x, y, yaw = round(lat * 1e7), round(lon * 1e7), math.radians(90.0)
        frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT  # z = 6 m above home
        assert gcs.command(reposition, -1, 0, 0, yaw, 0, 0, 6.0, x=x, y=y, frame=frame) == ACCEPTED
        pose = wait_pose(mv, gcs, lambda p: abs(p.enu_m[1] - 8.0) < 0.05, 5.0)
        assert pose.rel_alt_m == pytest.approx(6.0, abs=0.05)
        assert gcs.command(set_mode, 1.0, 4.0, 6.0) == ACCEPTED  # Land
        wait_pose(mv, gcs, lambda p: not p.armed, 10.0)


@pytest.mark.slow
def test_failsafe_without_ground_station_heartbeats() -> None:
    cfg = VehicleConfig(clock_rate=8.0, gcs_timeout_s=0.5, failsafe_rtl_after_s=5.0,
                        rtl_altitude_m=8.0, takeoff_alt_m=5.0)  # fmt: skip
    with raw_link(cfg) as (mv, gcs):
        assert gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == ACCEPTED
        assert gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF) == ACCEPTED
        wait_pose(mv, gcs, lambda p: p.mode == FlightMode.HOLD, 5.0)
        lat, lon, alt = point(cfg, 60.0, 0.0, 5.0)
        x, y = round(lat * 1e7), round(lon * 1e7)
        assert gcs.command(mavlink.MAV_CMD_DO_REPOSITION, *[math.nan] * 6, alt, x=x, y=y) == 0
        wait_pose(mv, gcs, lambda p: p.vel_enu_m_s[0] > 1.0, 5.0)
        gcs.heartbeats = False  # the link goes quiet mid-flight
        t0, modes = time.monotonic(), []
        while time.monotonic() - t0 < 15.0 and (mv.pose().armed or not modes):
            pose = mv.pose()
            if not modes or modes[-1][0] != pose.mode:
                modes.append((pose.mode, time.monotonic() - t0, pose))
            gcs.pump(timeout=0.02)
        log.info("failsafe modes: %s", [(m, round(t, 2)) for m, t, _ in modes])
        assert [m for m, _, _ in modes] == [FlightMode.HOLD, FlightMode.RTL]
        rtl_at, rtl_pose = modes[1][1:]
        assert rtl_at > cfg.gcs_timeout_s  # Hold first, RTL after failsafe_rtl_after_s
        assert rtl_pose.enu_m[0] < 40.0 and math.hypot(*rtl_pose.vel_enu_m_s[:2]) < 0.1  # it held
        pose = mv.pose()
        assert not pose.armed and pose.landed == LandedState.ON_GROUND
        assert math.hypot(*pose.enu_m) < 0.5


# --- MAVLink with the real MAVSDK 4.1 client ---


async def first(stream: AsyncIterator[T], pred: Callable[[T], bool], timeout: float) -> T:
    """The first item of a MAVSDK stream that satisfies ``pred``; closes the stream after."""

    async def scan() -> T:
        async for item in stream:
            if pred(item):
                return item
        raise AssertionError("stream ended")

    try:
        return await asyncio.wait_for(scan(), timeout)
    finally:
        await stream.aclose()  # type: ignore[attr-defined]


async def mavsdk_flight(mv: MavlinkVehicle) -> dict[str, float]:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.gimbal import ControlMode, GimbalAsync, GimbalMode, SendMode
    from mavsdk.asyncio.plugins.telemetry import FlightMode as Mode
    from mavsdk.asyncio.plugins.telemetry import LandedState as Landed
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    cfg, stats, t0 = mv.config, {}, time.monotonic()
    drone = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await drone.add_any_connection(mv.connection_url)
        system = await drone.first_autopilot(timeout_s=5.0)
        assert system is not None
        stats["connect_s"] = time.monotonic() - t0
        telemetry, action, gimbal = TelemetryAsync(system), ActionAsync(system), GimbalAsync(system)
        await first(
            telemetry.subscribe_health(),
            lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable,
            5.0,
        )
        stats["healthy_s"] = time.monotonic() - t0
        await action.set_takeoff_altitude(10.0)
        await action.arm()
        await first(telemetry.subscribe_armed(), bool, 3.0)
        await action.takeoff()
        await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 9.8, 10.0)
        await first(telemetry.subscribe_flight_mode(), lambda m: m == Mode.HOLD, 5.0)
        lat, lon, alt = point(cfg, 30.0, 40.0, 15.0)  # 50 m away; goto takes AMSL altitude
        t_goto = time.monotonic()
        await action.goto_location(lat, lon, alt, 135.0)

        def error_m(p: Any) -> float:
            e, n, u = pymap3d.geodetic2enu(
                p.latitude_deg, p.longitude_deg, p.absolute_altitude_m, lat, lon, alt
            )
            return math.hypot(e, n, u)

        pos = await first(telemetry.subscribe_position(), lambda p: error_m(p) < 1.0, 10.0)
        stats["goto_s"] = time.monotonic() - t_goto
        heading = await first(
            telemetry.subscribe_heading(), lambda h: abs(h.heading_deg - 135.0) < 3.0, 5.0
        )
        stats["goto_error_m"], stats["heading_deg"] = error_m(pos), heading.heading_deg
        pos = await first(telemetry.subscribe_position(), lambda p: error_m(p) < 0.05, 3.0)
        stats["settled_s"] = time.monotonic() - t_goto  # and it settles within 5 cm

        gimbals = await first(gimbal.subscribe_gimbal_list(), lambda g: len(g.gimbals) > 0, 5.0)
        gid = gimbals.gimbals[0].gimbal_id
        await gimbal.take_control(gid, ControlMode.PRIMARY)
        await gimbal.set_angles(gid, 0.0, -30.0, 0.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE)
        att = await first(
            gimbal.subscribe_attitude(),
            lambda a: abs(a.euler_angle_forward.pitch_deg + 30.0) < 0.5,
            5.0,
        )
        stats["gimbal_pitch_deg"] = att.euler_angle_forward.pitch_deg
        assert mv.pose().gimbal_pitch_deg == pytest.approx(-30.0)

        await action.land()
        await first(telemetry.subscribe_armed(), lambda a: not a, 15.0)
        await first(telemetry.subscribe_landed_state(), lambda s: s == Landed.ON_GROUND, 3.0)
        stats["total_s"] = time.monotonic() - t0
        return stats
    finally:
        drone.destroy()


@pytest.mark.slow
def test_mavsdk_flies_the_vehicle() -> None:
    cfg = VehicleConfig(clock_rate=8.0)
    with MavlinkVehicle(cfg) as mv:
        stats = run(mavsdk_flight(mv), 45.0)
        log.info("MAVSDK flight: %s", stats)
        pose = mv.pose()
    assert not pose.armed and pose.landed == LandedState.ON_GROUND
    assert pose.enu_m[:2] == pytest.approx((30.0, 40.0), abs=1.0)
    assert pose.gimbal_pitch_deg == pytest.approx(-30.0)


def test_clock_runs_faster_than_the_wall() -> None:
    w0 = time.monotonic()
    with MavlinkVehicle(VehicleConfig(clock_rate=6.0)) as mv:
        time.sleep(0.5)
        sim, wall = mv.pose().time_s, time.monotonic() - w0
    assert 6.0 * (wall - 0.15) <= sim <= 6.0 * wall
