"""A kinematic multicopter with PX4's flight modes: the physics behind the simulated vehicle.

No forces, no attitude dynamics: position and velocity follow commanded targets under hard
bounds on speed, acceleration and yaw/gimbal rate, which is what the agent's timing and the
camera's pose depend on. The state machine copies PX4's observable behaviour (Takeoff -> Hold,
Land -> disarm, RTL = climb, return, land; a lost ground-station link -> Hold, then RTL) so that
code written against this vehicle flies a real PX4 vehicle the same way.

Frame: local ENU (x east, y north, z up) in metres from the home position, which is on the
ground; geodetic conversions go through pymap3d. Headings are compass degrees (0 north,
clockwise), as MAVLink reports them. Time is simulated: ``step(dt)`` advances it, and the MAVLink
endpoint runs it ``clock_rate`` times faster than the wall.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, fields

import numpy as np
import pymap3d

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VehicleConfig:
    """Limits and behaviour of the simulated vehicle (defaults: a small quad, PX4-like)."""

    home_lat_deg: float = 37.4
    """Home (and takeoff) latitude; a field location so tests never depend on a real site."""
    home_lon_deg: float = -122.0
    home_alt_amsl_m: float = 10.0
    """Ground altitude at home, above mean sea level; the ground is flat at this height."""
    max_speed_m_s: float = 5.0
    """Horizontal speed bound (the paper's 3DR Solo flies its orbit at about 5 m/s)."""
    max_accel_m_s2: float = 2.5
    """Acceleration bound, applied to the horizontal vector and to the vertical separately."""
    max_climb_m_s: float = 2.0
    max_descent_m_s: float = 1.5
    max_yaw_rate_deg_s: float = 60.0
    max_gimbal_rate_deg_s: float = 90.0
    gimbal_pitch_range_deg: tuple[float, float] = (-90.0, 30.0)
    """Mechanical pitch limits of the gimbal (negative is down)."""
    fixed_camera_pitch_deg: float | None = None
    """None: the camera is on a gimbal the autopilot manages. A number: there is no gimbal,
    the camera is fixed at this pitch (negative is down), and gimbal commands go unanswered,
    as on PX4's stock airframe."""
    takeoff_alt_m: float = 10.0
    """Default takeoff altitude above home (PX4's MIS_TAKEOFF_ALT)."""
    arrival_tolerance_m: float = 0.2
    """Distance at which takeoff and RTL phases count as reached."""
    disarm_after_land_s: float = 2.0
    """Auto-disarm this long after touchdown (PX4's COM_DISARM_LAND), in sim seconds."""
    offboard_timeout_s: float = 1.0
    """No offboard setpoint for this long (wall seconds, as PX4's COM_OF_LOSS_T) -> Hold; and
    Offboard mode is refused unless a setpoint came within it."""
    offboard_gain_per_s: float = 1.0
    """Offboard position error gain (1/s): velocity = feed-forward + gain * error (PX4's
    MPC_XY_P is 0.95)."""
    gcs_timeout_s: float = 3.0
    """No ground-station HEARTBEAT for this long -> Hold. Wall seconds: the GCS runs on the
    wall clock, so its 1 Hz heartbeat does not speed up with ``clock_rate``."""
    failsafe_rtl_after_s: float = 5.0
    """Sim seconds in the failsafe Hold, link still lost, before switching to RTL."""
    rtl_altitude_m: float = 15.0
    """RTL climbs to at least this height above home before returning (PX4's RTL_RETURN_ALT)."""
    clock_rate: float = 1.0
    """Sim seconds per wall second for real-time loops; tests run 4-8x."""
    physics_dt_s: float = 0.02
    """Largest integration step, sim seconds (50 Hz)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name.startswith(("max_", "clock_", "physics_", "offboard_")) and not value > 0.0:
                raise ValueError(f"VehicleConfig.{f.name} must be > 0, got {value}")

    def enu(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        """Geodetic -> ENU metres from home."""
        home = (self.home_lat_deg, self.home_lon_deg, self.home_alt_amsl_m)
        e, n, u = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_amsl_m, *home)
        return np.array([e, n, u], dtype=np.float64)

    def geodetic(self, enu: np.ndarray) -> tuple[float, float, float]:
        """ENU metres from home -> (lat deg, lon deg, alt AMSL m)."""
        home = (self.home_lat_deg, self.home_lon_deg, self.home_alt_amsl_m)
        lat, lon, alt = pymap3d.enu2geodetic(float(enu[0]), float(enu[1]), float(enu[2]), *home)
        return float(lat), float(lon), float(alt)


class FlightMode(enum.Enum):
    """PX4 flight modes the vehicle implements; the value is PX4's (main mode, sub mode)."""

    HOLD = (4, 3)  # AUTO.LOITER
    TAKEOFF = (4, 2)
    LAND = (4, 6)
    RTL = (4, 5)
    ORBIT = (3, 1)  # POSCTL.ORBIT
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode as PX4 packs it: main << 16 | sub << 24."""
        main, sub = self.value
        return main << 16 | sub << 24


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE values, as EXTENDED_SYS_STATE reports them."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKING_OFF = 3
    LANDING = 4


@dataclass(frozen=True)
class VehiclePose:
    """Snapshot of the vehicle: immutable, so it can be handed across threads.

    ``time_s`` is sim time, ``rel_alt_m`` the height above home, ``enu_m`` the position from home.
    """

    time_s: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    rel_alt_m: float
    enu_m: tuple[float, float, float]
    vel_enu_m_s: tuple[float, float, float]
    yaw_deg: float
    """Compass heading of the nose, [0, 360)."""
    gimbal_pitch_deg: float
    """Camera pitch, negative is down."""
    gimbal_yaw_deg: float
    """Camera yaw relative to the nose (yaw-follow), positive clockwise."""
    armed: bool
    mode: FlightMode
    landed: LandedState

    @property
    def camera_heading_deg(self) -> float:
        """Compass heading the camera looks along."""
        return (self.yaw_deg + self.gimbal_yaw_deg) % 360.0


def _or(value: float, default: float) -> float:
    """MAVLink's convention: NaN means "keep the current value"."""
    return default if math.isnan(value) else value


def _wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def _toward_angle(current: float, target: float, max_step: float) -> float:
    """Turn the short way round by at most ``max_step`` degrees."""
    return current + max(-max_step, min(max_step, _wrap180(target - current)))


def _track(p: np.ndarray, v: np.ndarray, target: np.ndarray, vmax: float, accel: float,
           dt: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """One step toward ``target`` with |v| <= vmax and |dv/dt| <= accel, never overshooting.

    The commanded speed follows the braking curve sqrt(2 a_b d) with a_b = accel / 2: a discrete
    step can always keep up with that curve within the acceleration bound, and in the last step
    the speed left is below accel * dt, so stopping exactly on the target stays within bounds.
    """
    delta = target - p
    dist = float(np.linalg.norm(delta))
    if dist < 1e-9:
        if float(np.linalg.norm(v)) <= accel * dt + 1e-12:
            return target.copy(), np.zeros_like(v)
        desired = np.zeros_like(v)
    else:
        speed = min(vmax, math.sqrt(accel * dist), dist / dt)
        desired = delta / dist * speed
    dv = desired - v
    n = float(np.linalg.norm(dv))
    if n > accel * dt:
        dv *= accel * dt / n
    v = v + dv
    return p + v * dt, v


class KinematicVehicle:
    """Pure-Python vehicle state and PX4-like state machine; not thread-safe (wrap it).

    Commands return whether they were accepted, as a COMMAND_ACK would say.
    """

    def __init__(self, config: VehicleConfig | None = None) -> None:
        self.config = cfg = config or VehicleConfig()
        self.time_s, self.yaw_deg = 0.0, 0.0
        self.pos, self.vel = np.zeros(3), np.zeros(3)
        fixed = [cfg.fixed_camera_pitch_deg or 0.0, 0.0]
        self.gimbal = np.array(fixed)  # pitch, yaw relative to the nose
        self.armed, self.mode, self.landed = False, FlightMode.HOLD, LandedState.ON_GROUND
        self.takeoff_alt_m, self.rtl_altitude_m = cfg.takeoff_alt_m, cfg.rtl_altitude_m
        self.cruise_speed_m_s = cfg.max_speed_m_s
        self._target, self._target_yaw, self._gimbal_target = np.zeros(3), 0.0, np.array(fixed)
        self._rtl_phase = ""  # "climb", "return", "land"
        self._orbit: tuple[float, float, float, float, float] | None = None
        self._setpoint: tuple[np.ndarray, np.ndarray] | None = None  # offboard ENU pos, vel
        self._setpoint_yaw = math.nan
        self._landed_at: float | None = None
        self._link_lost_at: float | None = None

    @property
    def in_air(self) -> bool:
        return self.landed != LandedState.ON_GROUND

    def _flying(self, what: str) -> bool:
        ok = self.armed and self.in_air
        if not ok:
            log.info("%s refused: not flying", what)
        return ok

    def arm(self) -> bool:
        """Arm (the simulated preflight checks always pass); a no-op when already armed."""
        self.armed = True
        return True

    def disarm(self, force: bool = False) -> bool:
        """Disarm; refused in the air (it would drop the vehicle) unless forced."""
        if self.in_air and not force:
            log.info("disarm refused: in the air")
            return False
        self.armed, self._landed_at, self.landed = False, None, LandedState.ON_GROUND
        self.vel[:], self.pos[2] = 0.0, 0.0  # a forced disarm in the air drops the vehicle
        return True

    def takeoff(self, alt_rel_m: float = math.nan) -> bool:
        """Climb straight up to ``alt_rel_m`` above home (NaN: MIS_TAKEOFF_ALT), then Hold."""
        alt = _or(alt_rel_m, self.takeoff_alt_m)
        if not self.armed or not alt > 0.0:
            log.info("takeoff refused: armed %s, altitude %.1f m", self.armed, alt)
            return False
        self._set_mode(FlightMode.TAKEOFF)
        self._target = np.array([self.pos[0], self.pos[1], alt])
        self._target_yaw = self.yaw_deg
        if not self.in_air:
            self.landed = LandedState.TAKING_OFF
        return True

    def goto(self, lat_deg: float, lon_deg: float, alt_amsl_m: float,
             yaw_deg: float = math.nan) -> bool:  # fmt: skip
        """Fly to a point in Hold (DO_REPOSITION semantics); NaN fields keep the current value."""
        if not self._flying("goto"):
            return False
        lat, lon, alt = self.config.geodetic(self.pos)
        target = self.config.enu(_or(lat_deg, lat), _or(lon_deg, lon), _or(alt_amsl_m, alt))
        self._set_mode(FlightMode.HOLD)
        self._target = np.array([target[0], target[1], max(target[2], 0.0)])
        self._target_yaw = _or(yaw_deg, self.yaw_deg) % 360.0
        return True

    def hold(self) -> bool:
        """Brake (on the braking curve the tracker follows) and hold where the vehicle stops."""
        self._set_mode(FlightMode.HOLD)
        self._target, self._target_yaw = self.pos.copy(), self.yaw_deg
        if self.in_air:
            for axis in (slice(0, 2), slice(2, 3)):
                v = self.vel[axis]
                self._target[axis] += v * float(np.linalg.norm(v)) / self.config.max_accel_m_s2
            self._target[2] = max(self._target[2], 0.0)
        return True

    def land(self) -> bool:
        """Stop, then descend to the ground below and disarm."""
        if not self._flying("land"):
            return False
        self.hold()
        self._set_mode(FlightMode.LAND)
        self._target[2], self.landed = 0.0, LandedState.LANDING
        return True

    def rtl(self) -> bool:
        """Climb to the RTL altitude, fly home, land."""
        if not self._flying("rtl"):
            return False
        self.hold()
        self._set_mode(FlightMode.RTL)
        self._rtl_phase, self._target[2] = "climb", max(self.pos[2], self.rtl_altitude_m)
        return True

    def orbit(self, centre_lat: float, centre_lon: float, alt_amsl_m: float, radius_m: float,
              speed_m_s: float = math.nan) -> bool:  # fmt: skip
        """Circle a point facing it (DO_ORBIT); radius > 0 is clockwise seen from above.

        Minimal: the tracker chases a carrot ahead of the vehicle, just outside the circle, at
        ``speed_m_s`` bounded so that the centripetal acceleration stays below half the bound.
        """
        if not self._flying("orbit") or abs(radius_m) < 1.0:
            return False
        alt = _or(alt_amsl_m, self.config.geodetic(self.pos)[2])
        c, r = self.config.enu(centre_lat, centre_lon, alt), abs(radius_m)
        limit = min(self.cruise_speed_m_s, math.sqrt(self.config.max_accel_m_s2 / 2.0 * r))
        self._set_mode(FlightMode.ORBIT)
        speed = min(abs(_or(speed_m_s, limit)), limit)
        self._orbit = (c[0], c[1], r, -1.0 if radius_m > 0 else 1.0, speed)
        self._target[2] = max(c[2], 0.0)
        return True

    def set_offboard_setpoint(self, position_enu: np.ndarray, velocity_enu: np.ndarray,
                              yaw_deg: float = math.nan) -> None:  # fmt: skip
        """The offboard setpoint (SET_POSITION_TARGET_LOCAL_NED): a position from home with a
        velocity feed-forward and a heading (NaN: keep); flown only in Offboard mode."""
        self._setpoint = (np.array(position_enu, dtype=float), np.array(velocity_enu, dtype=float))
        self._setpoint_yaw = yaw_deg
        if self.mode == FlightMode.OFFBOARD and not math.isnan(yaw_deg):
            self._target_yaw = yaw_deg % 360.0

    def offboard(self) -> bool:
        """Enter Offboard mode (the MAVLink side checks that setpoints are streaming)."""
        if not self._flying("offboard") or self._setpoint is None:
            return False
        self._set_mode(FlightMode.OFFBOARD)
        yaw = self._setpoint_yaw
        self._target_yaw = self.yaw_deg if math.isnan(yaw) else yaw % 360.0
        return True

    def set_gimbal(self, pitch_deg: float = math.nan, yaw_deg: float = math.nan) -> bool:
        """Point the camera; NaN keeps an axis, pitch is clamped to the mechanical range. A
        fixed camera does not move (False)."""
        if self.config.fixed_camera_pitch_deg is not None:
            return False
        lo, hi = self.config.gimbal_pitch_range_deg
        self._gimbal_target[0] = min(hi, max(lo, _or(pitch_deg, self._gimbal_target[0])))
        self._gimbal_target[1] = _wrap180(_or(yaw_deg, self._gimbal_target[1]))
        return True

    def set_gcs_link(self, ok: bool) -> None:
        """Tell the failsafe whether the ground-station link is alive (called every loop)."""
        if ok:
            self._link_lost_at = None
        elif self._link_lost_at is None:
            self._link_lost_at = self.time_s
            if self.armed and self.in_air and self.mode not in (FlightMode.LAND, FlightMode.RTL):
                log.warning("ground-station link lost: Hold")
                self.hold()

    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` sim seconds, in steps of at most physics_dt_s."""
        n = max(1, math.ceil(dt / self.config.physics_dt_s - 1e-9))
        for _ in range(n):
            self._step(dt / n)

    def _step(self, dt: float) -> None:
        cfg = self.config
        self.time_s += dt
        self._failsafe()
        g = cfg.max_gimbal_rate_deg_s * dt
        self.gimbal[0] = _toward_angle(self.gimbal[0], self._gimbal_target[0], g)
        self.gimbal[1] = _wrap180(_toward_angle(self.gimbal[1], self._gimbal_target[1], g))
        if not self.armed or not self.in_air:
            self.vel[:] = 0.0
            t = self._landed_at
            if self.armed and t is not None and self.time_s - t >= cfg.disarm_after_land_s:
                log.info("landed: auto-disarm")
                self.disarm()
            return
        speed = min(self.cruise_speed_m_s, cfg.max_speed_m_s)
        if self._orbit is not None:
            e, n, r, sign, speed = self._orbit
            lead = min(10.0 / r, 0.8)  # carrot angle ahead, radians
            phi = math.atan2(self.pos[1] - n, self.pos[0] - e) + sign * lead
            reach = r / math.cos(lead)  # so that on the circle the chase is purely tangential
            self._target[:2] = (e + reach * math.cos(phi), n + reach * math.sin(phi))
            self._target_yaw = self._yaw_to(e, n)
        if self.mode == FlightMode.OFFBOARD and self._setpoint is not None:
            self._follow_setpoint(*self._setpoint, dt)
        else:
            self.pos[:2], self.vel[:2] = _track(self.pos[:2], self.vel[:2], self._target[:2],
                                                speed, cfg.max_accel_m_s2, dt)  # fmt: skip
            vz = cfg.max_climb_m_s if self._target[2] >= self.pos[2] else cfg.max_descent_m_s
            p, self.vel[2:] = _track(self.pos[2:], self.vel[2:], self._target[2:], vz,
                                     cfg.max_accel_m_s2, dt)  # fmt: skip
            self.pos[2:] = np.maximum(p, 0.0)
        turn = cfg.max_yaw_rate_deg_s * dt
        self.yaw_deg = _toward_angle(self.yaw_deg, self._target_yaw, turn) % 360.0
        self._advance_modes()

    def _follow_setpoint(self, target: np.ndarray, feed_forward: np.ndarray, dt: float) -> None:
        """Offboard: velocity = feed-forward + gain * position error, within the speed, climb
        and acceleration bounds (a position controller's outer loop, as PX4's); the
        correction's speed follows the braking curve of half the acceleration bound, as
        :func:`_track` does, so a vehicle that lags its setpoint does not overshoot it."""
        cfg = self.config
        wanted = np.array(feed_forward, dtype=float)
        for axis in (slice(0, 2), slice(2, 3)):  # the correction brakes in time: no overshoot
            error = target[axis] - self.pos[axis]
            dist = float(np.linalg.norm(error))
            if dist > 1e-9:
                speed = min(cfg.offboard_gain_per_s * dist, math.sqrt(cfg.max_accel_m_s2 * dist))
                wanted[axis] += error / dist * speed
        horizontal = float(np.linalg.norm(wanted[:2]))
        if horizontal > cfg.max_speed_m_s:
            wanted[:2] *= cfg.max_speed_m_s / horizontal
        wanted[2] = min(cfg.max_climb_m_s, max(-cfg.max_descent_m_s, wanted[2]))
        dv = wanted - self.vel
        for axis in (slice(0, 2), slice(2, 3)):
            n = float(np.linalg.norm(dv[axis]))
            if n > cfg.max_accel_m_s2 * dt:
                dv[axis] *= cfg.max_accel_m_s2 * dt / n
        self.vel += dv
        self.pos += self.vel * dt
        self.pos[2] = max(self.pos[2], 0.0)
        self._target = self.pos.copy()  # leaving Offboard (Hold) brakes from here

    def _advance_modes(self) -> None:
        """Mode transitions on arrival: takeoff -> Hold, RTL legs, touchdown."""
        arrived = bool(np.linalg.norm(self._target - self.pos) < self.config.arrival_tolerance_m
                       and np.linalg.norm(self.vel) < 0.1)  # fmt: skip
        if self.mode == FlightMode.TAKEOFF and arrived:
            self._set_mode(FlightMode.HOLD)
        elif self.mode == FlightMode.RTL and arrived and self._rtl_phase == "climb":
            self._rtl_phase, self._target[:2] = "return", 0.0
        elif self.mode == FlightMode.RTL and arrived and self._rtl_phase == "return":
            self._rtl_phase, self._target[2], self.landed = "land", 0.0, LandedState.LANDING
        if self.landed == LandedState.LANDING and self.pos[2] <= 1e-6 and self.vel[2] >= -1e-6:
            log.info("touchdown at %s", np.round(self.pos[:2], 2))
            self.landed, self._landed_at = LandedState.ON_GROUND, self.time_s
            self.vel[:] = 0.0

    def _failsafe(self) -> None:
        """Link lost and still in the failsafe Hold for failsafe_rtl_after_s: RTL."""
        t = self._link_lost_at
        lost_for = -1.0 if t is None else self.time_s - t
        held = self.mode == FlightMode.HOLD and self.armed and self.in_air
        if held and lost_for >= self.config.failsafe_rtl_after_s:
            log.warning("ground-station link still lost: RTL")
            self.rtl()

    def _set_mode(self, mode: FlightMode) -> None:
        self._orbit = self._orbit if mode == FlightMode.ORBIT else None
        self._rtl_phase = self._rtl_phase if mode == FlightMode.RTL else ""
        if self.landed != LandedState.ON_GROUND:
            self.landed = LandedState.IN_AIR  # takeoff(), land() and RTL's last leg say otherwise
        if mode != self.mode:
            log.info("mode %s -> %s", self.mode.name, mode.name)
        self.mode = mode

    def _yaw_to(self, east: float, north: float) -> float:
        return math.degrees(math.atan2(east - self.pos[0], north - self.pos[1])) % 360.0

    def pose(self) -> VehiclePose:
        """Snapshot of the current state."""
        lat, lon, alt = self.config.geodetic(self.pos)
        p, v = self.pos.tolist(), self.vel.tolist()
        return VehiclePose(
            time_s=self.time_s, lat_deg=lat, lon_deg=lon, alt_amsl_m=alt,
            rel_alt_m=alt - self.config.home_alt_amsl_m, enu_m=(p[0], p[1], p[2]),
            vel_enu_m_s=(v[0], v[1], v[2]), yaw_deg=float(self.yaw_deg),
            gimbal_pitch_deg=float(self.gimbal[0]), gimbal_yaw_deg=float(self.gimbal[1]),
            armed=self.armed, mode=self.mode, landed=self.landed,
        )  # fmt: skip
