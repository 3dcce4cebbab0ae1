"""The simulated vehicle as a MAVLink 2 autopilot on UDP: what MAVSDK or QGroundControl talk to.

It imitates PX4 closely enough for MAVSDK 4.x (see REFERENCE.md section 2 for the messages MAVSDK
needs): HEARTBEAT with PX4's custom modes, health bits in SYS_STATUS, position, attitude, landed
state, home, a gimbal v2 manager (the autopilot itself, for non-MAVLink gimbal device 1), the
commands a mission runner sends, and parameters. Every command gets a COMMAND_ACK.

Networking: one UDP socket bound to 127.0.0.1 (never all interfaces) that sends to the ground
station's port, where MAVSDK listens with ``udpin://127.0.0.1:PORT``; the GCS answers to the
socket's address. A background thread receives, steps the kinematics ``clock_rate`` times faster
than the wall, and streams telemetry at wall-clock rates (MAVSDK's waits are in wall time).
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl.vehicle import FlightMode, KinematicVehicle, VehicleConfig, VehiclePose

log = logging.getLogger(__name__)

M = mavlink
ACCEPTED, DENIED, UNSUPPORTED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED
GIMBAL_DEVICE_ID = 1
"""Gimbal device id the autopilot manages (1-6 are non-MAVLink gimbals in gimbal protocol v2)."""
PARAMS = {
    "MIS_TAKEOFF_ALT": "takeoff_alt_m",
    "RTL_RETURN_ALT": "rtl_altitude_m",
    "MPC_XY_CRUISE": "cruise_speed_m_s",
}
"""PX4 parameters served (all REAL32), and the KinematicVehicle attribute each one is."""
INT_PARAMS = {"NAV_DLL_ACT": 2}
"""PX4 integer parameters served read-only: the link-loss action is Return (2), which the
built-in failsafe does (Hold, then RTL). Sent bytewise, as PX4 sends its INT32 parameters."""
PARAM_NAMES = (*PARAMS, *INT_PARAMS)
"""Every parameter served, in index order (PARAM_VALUE's count and index, PARAM_REQUEST_*)."""
SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_PREARM_CHECK
)  # fmt: skip
"""SYS_STATUS bits, present, enabled and healthy: MAVSDK's global-position-ok and armable."""
GIMBAL_MESSAGES = (
    M.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS,
    M.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS,
    M.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION,
    M.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION,
)
"""What a vehicle without a gimbal never sends."""
GIMBAL_COMMANDS = (M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW)
"""What a vehicle without a gimbal never acknowledges (PX4's stock airframe: no ACK at all)."""
GIMBAL_CAPS = 32 | 256 | 512
"""HAS_PITCH_AXIS | HAS_YAW_AXIS | HAS_YAW_FOLLOW, the same bits for gimbal manager and device."""
MODES = {m.value: m for m in FlightMode}
INT32_MAX = 2**31 - 1


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (bind port 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class MavlinkVehicle:
    """A KinematicVehicle behind a MAVLink 2 UDP endpoint, run by a background thread.

    ``gcs_port`` is where the ground station listens (default: a free port; connect with
    ``connection_url``); ``port`` is this vehicle's own port (0: any free one).
    """

    def __init__(self, config: VehicleConfig | None = None,
                 vehicle: KinematicVehicle | None = None, *, gcs_port: int | None = None,
                 port: int = 0, system_id: int = 1, rate_hz: float = 50.0) -> None:  # fmt: skip
        self.config = config or (vehicle.config if vehicle else VehicleConfig())
        self.vehicle = vehicle or KinematicVehicle(self.config)
        self.system_id, self._tick = system_id, 1.0 / rate_hz
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", port))
        self._sock.setblocking(False)
        self._gcs = ("127.0.0.1", gcs_port or free_udp_port())
        sink = SimpleNamespace(write=self._write)  # pymavlink writes packed messages to a file
        self._mav = mavlink.MAVLink(sink, system_id, M.MAV_COMP_ID_AUTOPILOT1)
        self._rx = self._parser()
        self._lock, self._stop = threading.RLock(), threading.Event()
        self._thread: threading.Thread | None = None
        self._last_gcs_heartbeat: float | None = None
        self._last_setpoint: float | None = None  # wall time of the last offboard setpoint
        self._fence_upload: list[Any] = []  # MISSION_ITEM_INTs of a fence being uploaded
        self._fence_count = 0
        self.fence: list[Any] = []
        """The geofence items last uploaded (MISSION_ITEM_INT, mission type FENCE); kept, not
        enforced: the vehicle's failsafe is link loss alone."""
        self._gimbal_owner = (0, 0)
        self._streams: dict[int, list[Any]] = {}  # msg id -> [interval s, next due, builder]
        for msg_id, hz, build in (
            (M.MAVLINK_MSG_ID_HEARTBEAT, 5, self._heartbeat),
            (M.MAVLINK_MSG_ID_SYS_STATUS, 2, self._sys_status),
            (M.MAVLINK_MSG_ID_HOME_POSITION, 1, self._home),
            (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 20, self._global_position),
            (M.MAVLINK_MSG_ID_ATTITUDE, 20, self._attitude),
            (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20, self._local_position),
            (M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5, self._extended_sys_state),
            (M.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS, 10, self._gimbal_attitude),
            (M.MAVLINK_MSG_ID_GIMBAL_MANAGER_STATUS, 1, self._gimbal_status),
        ):  # fmt: skip
            if msg_id in GIMBAL_MESSAGES and not self.has_gimbal:
                continue
            self._streams[msg_id] = [1.0 / hz, 0.0, build]

    # --- public API ---

    @property
    def has_gimbal(self) -> bool:
        """Whether the camera is on a gimbal this autopilot manages (else it is fixed)."""
        return self.config.fixed_camera_pitch_deg is None

    @property
    def ports(self) -> tuple[int, int]:
        """(this vehicle's UDP port, the ground station's UDP port), both on 127.0.0.1."""
        return int(self._sock.getsockname()[1]), self._gcs[1]

    @property
    def connection_url(self) -> str:
        """What the ground station connects with, e.g. ``udpin://127.0.0.1:14540``."""
        return f"udpin://127.0.0.1:{self._gcs[1]}"

    def pose(self) -> VehiclePose:
        """Current state, safe to call from any thread (the simulated camera does)."""
        with self._lock:
            return self.vehicle.pose()

    def call(self, fn: Callable[[KinematicVehicle], Any]) -> Any:
        """Run ``fn(vehicle)`` under the lock: direct access for tests and simulators."""
        with self._lock:
            return fn(self.vehicle)

    def start(self) -> MavlinkVehicle:
        """Start the loop thread; returns self."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="mavlink-vehicle", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop and close the socket; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._sock.close()

    def __enter__(self) -> MavlinkVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- loop ---

    def _write(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self._gcs)
        except OSError as e:  # nobody listening yet: UDP just drops it
            log.debug("send failed: %s", e)

    def _run(self) -> None:
        last = next_tick = time.monotonic()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(
                    [self._sock], [], [], max(0.0, next_tick - time.monotonic())
                )
                if ready:
                    self._receive()
                now = time.monotonic()
                if now < next_tick:
                    continue
                next_tick = max(next_tick + self._tick, now)
                with self._lock:
                    hb = self._last_gcs_heartbeat
                    self.vehicle.set_gcs_link(hb is None or now - hb < self.config.gcs_timeout_s)
                    if self.vehicle.mode == FlightMode.OFFBOARD and not self._setpoints_fresh(now):
                        log.warning("offboard setpoints stopped: Hold")
                        self.vehicle.hold()
                    self.vehicle.step((now - last) * self.config.clock_rate)  # sim runs fast
                    last = now
                    self._send_streams(now)
            except OSError:
                if not self._stop.is_set():
                    log.exception("MAVLink vehicle loop")
                return

    def _receive(self) -> None:
        while True:
            try:
                data, _ = self._sock.recvfrom(65536)
            except BlockingIOError:
                return
            for msg in self._rx.parse_buffer(data) or ():
                try:
                    with self._lock:
                        self._handle(msg)
                except Exception:  # one odd message must not end the vehicle's loop
                    log.exception("handling %s", msg)
            if self._rx.buf_len():  # a datagram holds whole messages: drop a torn one
                self._rx = self._parser()

    def _setpoints_fresh(self, now: float) -> bool:
        t = self._last_setpoint
        return t is not None and now - t < self.config.offboard_timeout_s

    @staticmethod
    def _parser() -> Any:
        rx = mavlink.MAVLink(None)
        rx.robust_parsing = True  # garbage becomes BAD_DATA messages instead of exceptions
        return rx

    def _send_streams(self, now: float) -> None:
        for stream in self._streams.values():
            if stream[0] > 0.0 and now >= stream[1]:
                stream[1] = max(stream[1] + stream[0], now)
                self._mav.send(stream[2]())

    # --- incoming ---

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == M.MAV_TYPE_GCS:
                self._last_gcs_heartbeat = time.monotonic()
            return
        target = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        if target[0] not in (0, self.system_id) or target[1] not in (0, 1):
            return  # for another system or component (a camera, say): not ours to answer
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)
        elif kind == "PARAM_SET":
            name = str(msg.param_id).rstrip("\x00")
            if name in PARAMS and math.isfinite(msg.param_value) and msg.param_value > 0.0:
                setattr(self.vehicle, PARAMS[name], float(msg.param_value))
            self._param_value(name)
        elif kind == "PARAM_REQUEST_READ":
            i, names = msg.param_index, PARAM_NAMES
            self._param_value(names[i] if 0 <= i < len(names) else msg.param_id.rstrip("\x00"))
        elif kind == "PARAM_REQUEST_LIST":
            for name in PARAM_NAMES:
                self._param_value(name)
        elif kind in ("MISSION_COUNT", "MISSION_ITEM_INT"):
            self._fence_transfer(msg)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg)
        elif kind == "GIMBAL_MANAGER_SET_ATTITUDE" and all(map(math.isfinite, msg.q)):
            w, x, y, z = msg.q
            pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))))
            yaw = math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
            if not msg.flags & M.GIMBAL_MANAGER_FLAGS_YAW_LOCK:
                self.vehicle.set_gimbal(pitch, yaw)

    def _fence_transfer(self, msg: Any) -> None:
        """The mission protocol's upload, for geofences only: COUNT, then a REQUEST_INT for
        each item, then an ACK; missions and rally points are refused (UNSUPPORTED)."""
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        fence = M.MAV_MISSION_TYPE_FENCE
        if msg.mission_type != fence:
            self._mav.mission_ack_send(*to, M.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        if msg.get_type() == "MISSION_COUNT":
            self._fence_upload, self._fence_count = [], int(msg.count)
        elif msg.seq == len(self._fence_upload) < self._fence_count:
            self._fence_upload.append(msg)
        else:
            self._mav.mission_ack_send(*to, M.MAV_MISSION_INVALID_SEQUENCE, fence)
            return
        if len(self._fence_upload) < self._fence_count:
            self._mav.mission_request_int_send(*to, len(self._fence_upload), fence)
        else:
            self.fence = self._fence_upload
            self._mav.mission_ack_send(*to, M.MAV_MISSION_ACCEPTED, fence)
            log.info("geofence of %d items uploaded", len(self.fence))

    def _setpoint(self, msg: Any) -> None:
        """An offboard setpoint in the local NED frame, whose origin is home: position (needed),
        velocity feed-forward and yaw where the type mask does not ignore them."""
        mask = msg.type_mask
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED or mask & 0b111:
            log.info("offboard setpoint ignored: frame %d, type mask %#x", msg.coordinate_frame,
                     mask)  # fmt: skip
            return
        values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.yaw)
        if not all(map(math.isfinite, values[:3])):
            return
        velocity = [0.0, 0.0, 0.0] if mask & 0b111000 else [msg.vy, msg.vx, -msg.vz]
        yaw = math.nan if mask & 0x400 else math.degrees(msg.yaw)
        if not all(map(math.isfinite, velocity)):
            return
        self.vehicle.set_offboard_setpoint([msg.y, msg.x, -msg.z], velocity, yaw)
        self._last_setpoint = time.monotonic()

    def _param_value(self, name: str) -> None:
        """Echo a parameter; an unknown one gets no answer, as PX4 does."""
        if name not in PARAM_NAMES:
            log.info("unknown parameter %r", name)
            return
        if name in INT_PARAMS:
            value = struct.unpack("<f", struct.pack("<i", INT_PARAMS[name]))[0]
            kind = M.MAV_PARAM_TYPE_INT32
        else:
            value, kind = float(getattr(self.vehicle, PARAMS[name])), M.MAV_PARAM_TYPE_REAL32
        index = PARAM_NAMES.index(name)
        self._mav.param_value_send(name.encode(), value, kind, len(PARAM_NAMES), index)

    def _command(self, msg: Any) -> None:
        if msg.command in GIMBAL_COMMANDS and not self.has_gimbal:
            return  # nobody here to answer
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if msg.get_type() == "COMMAND_INT":
            frame = msg.frame
            p += [math.nan if v == INT32_MAX else v / 1e7 for v in (msg.x, msg.y)] + [msg.z]
        else:
            frame = M.MAV_FRAME_GLOBAL
            p += [msg.param5, msg.param6, msg.param7]
        try:
            result = self._execute(msg.command, p, frame)
        except (ValueError, OverflowError) as e:  # NaN where a number was needed, and the like
            log.info("command %d malformed: %s", msg.command, e)
            result = DENIED
        log.debug("command %d %s -> %d", msg.command, p, result)
        self._mav.command_ack_send(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        if result == ACCEPTED and msg.command == M.MAV_CMD_REQUEST_MESSAGE:
            self._send_requested(int(p[0]))

    def _execute(self, cmd: int, p: list[float], frame: int) -> int:
        """Carry out one command; returns the MAV_RESULT for its ack."""
        v, home_alt = self.vehicle, self.config.home_alt_amsl_m
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] not in (0.0, 1.0):
                return DENIED
            ok = v.arm() if p[0] == 1.0 else v.disarm(force=p[1] == 21196.0)
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            ok = v.takeoff(p[6] - home_alt)  # NaN altitude: MIS_TAKEOFF_ALT
        elif cmd == M.MAV_CMD_NAV_LAND:
            ok = v.land()
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            ok = v.rtl()
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            mode = MODES.get((int(p[1]), int(p[2])))
            actions = {FlightMode.HOLD: v.hold, FlightMode.TAKEOFF: v.takeoff,
                       FlightMode.LAND: v.land, FlightMode.RTL: v.rtl,
                       FlightMode.OFFBOARD: v.offboard}  # fmt: skip
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or mode not in actions:
                return DENIED
            if mode == FlightMode.OFFBOARD and not self._setpoints_fresh(time.monotonic()):
                return DENIED  # PX4 too: setpoints must stream before the switch
            ok = actions[mode]()
        elif cmd in (M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_DO_ORBIT):
            if frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                p[6] += home_alt
            elif frame not in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
                return DENIED
            if cmd == M.MAV_CMD_DO_ORBIT:
                pose = v.pose()
                lat, lon = (pose.lat_deg, pose.lon_deg) if math.isnan(p[4]) else (p[4], p[5])
                return ACCEPTED if v.orbit(lat, lon, p[6], p[0], p[1]) else DENIED
            if p[0] > 0.0:
                v.cruise_speed_m_s = min(p[0], self.config.max_speed_m_s)
            ok = v.goto(p[4], p[5], p[6], math.degrees(p[3]))
        elif cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            ok = p[1] > 0.0
            if ok:
                v.cruise_speed_m_s = min(p[1], self.config.max_speed_m_s)
        elif cmd == M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            if p[0] >= 0.0 and p[1] >= 0.0:
                self._gimbal_owner = (int(p[0]), int(p[1]))
            ok = True
        elif cmd == M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW:
            # Yaw is only followed in the vehicle frame (no HAS_YAW_LOCK capability is offered).
            ok = not int(p[4]) & M.GIMBAL_MANAGER_FLAGS_YAW_LOCK and v.set_gimbal(p[0], p[1])
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            gimbal_info = (280, 283) if self.has_gimbal else ()  # GIMBAL_MANAGER/DEVICE_INFO
            known = (*gimbal_info, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, *self._streams)
            return ACCEPTED if int(p[0]) in known else UNSUPPORTED
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            stream = self._streams.get(int(p[0]))
            if stream is None:
                return UNSUPPORTED
            stream[0] = -1.0 if p[1] < 0 else (p[1] / 1e6 if p[1] > 0 else stream[0])
            ok = True
        else:
            return UNSUPPORTED
        return ACCEPTED if ok else DENIED

    def _send_requested(self, msg_id: int) -> None:
        lo, hi = (math.radians(a) for a in self.config.gimbal_pitch_range_deg)
        if msg_id == M.MAVLINK_MSG_ID_GIMBAL_MANAGER_INFORMATION:
            self._mav.gimbal_manager_information_send(
                self._ms(), GIMBAL_CAPS, GIMBAL_DEVICE_ID, 0.0, 0.0, lo, hi, -math.pi, math.pi
            )
        elif msg_id == M.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION:  # MAVSDK asks until answered
            self._mav.gimbal_device_information_send(
                self._ms(), b"curiosity", b"kinematic", b"", 0, 0, 0, GIMBAL_CAPS, 0, 0.0, 0.0,
                lo, hi, -math.pi, math.pi, GIMBAL_DEVICE_ID,
            )  # fmt: skip
        elif msg_id == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:  # the local frame's origin: home
            c = self.config
            lat, lon = round(c.home_lat_deg * 1e7), round(c.home_lon_deg * 1e7)
            self._mav.gps_global_origin_send(lat, lon, round(c.home_alt_amsl_m * 1000.0), 0)
        else:
            self._mav.send(self._streams[msg_id][2]())

    # --- outgoing messages ---

    def _ms(self) -> int:
        return int(self.vehicle.time_s * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self) -> Any:
        v = self.vehicle
        armed = M.MAV_MODE_FLAG_SAFETY_ARMED if v.armed else 0
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | armed
        state = M.MAV_STATE_ACTIVE if v.armed else M.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(
            M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, v.mode.custom_mode, state
        )

    def _sys_status(self) -> Any:
        s = SENSORS  # present, enabled, healthy; 16 V battery, 100 %
        return self._mav.sys_status_encode(s, s, s, 0, 16000, -1, 100, 0, 0, 0, 0, 0, 0)

    def _home(self) -> Any:
        c = self.config
        lat, lon = round(c.home_lat_deg * 1e7), round(c.home_lon_deg * 1e7)
        alt_mm = round(c.home_alt_amsl_m * 1000.0)
        return self._mav.home_position_encode(lat, lon, alt_mm, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)

    def _global_position(self) -> Any:
        p = self.vehicle.pose()
        ve, vn, vu = (round(x * 100.0) for x in p.vel_enu_m_s)
        return self._mav.global_position_int_encode(
            self._ms(), round(p.lat_deg * 1e7), round(p.lon_deg * 1e7),
            round(p.alt_amsl_m * 1000.0), round(p.rel_alt_m * 1000.0), vn, ve, -vu,
            round(p.yaw_deg * 100.0) % 36000,
        )  # fmt: skip

    def _local_position(self) -> Any:
        p = self.vehicle.pose()
        (e, n, u), (ve, vn, vu) = p.enu_m, p.vel_enu_m_s
        return self._mav.local_position_ned_encode(self._ms(), n, e, -u, vn, ve, -vu)

    def _attitude(self) -> Any:
        yaw = math.radians((self.vehicle.yaw_deg + 180.0) % 360.0 - 180.0)
        return self._mav.attitude_encode(self._ms(), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)

    def _extended_sys_state(self) -> Any:
        # LandedState's values are MAV_LANDED_STATE's.
        return self._mav.extended_sys_state_encode(M.MAV_VTOL_STATE_MC, int(self.vehicle.landed))

    def _gimbal_attitude(self) -> Any:
        pitch, yaw = (math.radians(a) / 2.0 for a in self.vehicle.gimbal)
        q = [math.cos(yaw) * math.cos(pitch), -math.sin(yaw) * math.sin(pitch),
             math.cos(yaw) * math.sin(pitch), math.sin(yaw) * math.cos(pitch)]  # fmt: skip
        nan = math.nan
        return self._mav.gimbal_device_attitude_status_encode(
            0, 0, self._ms(), M.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME, q, nan, nan, nan, 0,
            nan, nan, GIMBAL_DEVICE_ID,
        )  # fmt: skip

    def _gimbal_status(self) -> Any:
        sysid, compid = self._gimbal_owner
        return self._mav.gimbal_manager_status_encode(
            self._ms(), 0, GIMBAL_DEVICE_ID, sysid, compid, 0, 0
        )
