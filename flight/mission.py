"""The mission: Algorithm 1 of the paper flown on a vehicle, one agent step at a time.

Linear steps, each awaited with a timeout: connect and wait for health, check the geofence, arm,
take off, fly to the first orbit point (yaw at the subject, gimbal at -theta); then per step grab
a fresh frame (the camera's native frame, which the operator labels and the recording keeps;
the trainee, the tracker and the agent see its square view, :func:`orbit.space.trainee_view`),
build the agent's state (:mod:`agent.observation`), choose an action and carry out
its plan under Algorithm 1's rules (:mod:`agent.steps`, the environment's own): a move flies to
the neighbouring orbit point while the previous view's training round runs in a worker thread; a
request asks the operator over MQTT; a stay trains on the tracked box. Then the tracker follows
into the next frame and everything is logged. At the end, and from a ``finally`` on any error,
Ctrl-C or lost link: hold, return and land.
"""

from __future__ import annotations

import asyncio
import logging
import resource
import signal
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from agent.idle import IdleConfig, IdleWatch
from agent.observation import Observation, draw_state, observation
from agent.steps import ACTION_NAMES, STAY, StepPlan, StepRules
from flight import recording
from flight.annotations import AnnotationLog
from flight.camera import CameraSource, CameraTimeout, Frame, StreamError, camera_source
from flight.configs import MissionConfig
from flight.geofence import GeoOrbit
from flight.operator import OperatorChannel, OperatorError, OperatorTimeout
from flight.orbit_moves import Mover, orbit_moves
from flight.preflight import prepare
from flight.resume import apply_progress, load_progress, recording_name, save_progress
from flight.runtime import ABANDONED, MissionInterrupted, Timings, interrupts, leaf
from flight.vehicle_link import AutopilotTookOver, LinkLost, Pose, VehicleLink
from orbit.coco import read_space
from orbit.durable import write_json_atomic
from orbit.space import (
    AGENT_SIZE,
    TRAINEE_SIZE,
    ExplorationSpace,
    SquareCrop,
    square_resized,
    trainee_view,
)
from trainee.detector import DETECTION_THRESHOLD, Detections

log = logging.getLogger(__name__)


FRAME_TRIES = 3
"""Frames a step takes at most to get one within the arrival gate (see _frame_on_station)."""


class Mission:
    """State of one flight; :meth:`run` flies it and returns the summary (also written)."""

    def __init__(self, config: MissionConfig) -> None:
        from agent.policies import make_policy
        from trainee.factory import make_detector
        from trainee.tracker import Tracker

        self.config = config
        if config.policy == "oracle":
            raise ValueError("the oracle policy needs the simulator's future views: not in flight")
        self.policy = make_policy(
            config.policy, checkpoint=config.checkpoint, guard=config.lap_guard()
        )
        self.policy.reset(seed=0)
        if config.idle is not None:
            self.idle_config = config.idle
        else:
            self.idle_config = IdleConfig() if config.policy == "agent" else IdleConfig(moves=0)
        self.detector = make_detector(config.detector)
        self.detector.reset(seed=0)
        self.tracker = Tracker()
        self.rules = StepRules(config.orbit, self.detector, self.tracker)
        self.rules.reset(config.start_view)
        self.geo = GeoOrbit(*config.subject, config.orbit)
        self.space: ExplorationSpace | None = None
        if config.eval_space is not None:  # views (and boxes) as the trainee sees them
            self.space = square_resized(read_space(config.eval_space), TRAINEE_SIZE)
        self.timings = Timings()
        self.actions: list[str] = []
        self.visited: list[dict[str, float]] = []
        """Where each move arrived (its gate), in the subject's frame."""
        self.framed: list[dict[str, float]] = []
        """Where the vehicle was when each step's frame was taken."""
        self.mover: Mover | None = None
        self.orbit_moves: str | None = None  # "arc" or "goto", once flying the orbit
        self.faults: list[str] = []
        self.requests = self.accepted = self.training_rounds = 0
        self.ap: float | None = None
        self.ap_history: list[float] = []
        self.safe_state = "not flown"
        self.camera_mount: str | None = None  # how the camera is pointed, once known
        self.link_loss_failsafe: str | None = None  # what the autopilot does if we vanish
        self.autopilot_fence: str | None = None  # the geofence's copy on the autopilot
        self.autopilot_messages: list[str] = []  # its warnings (STATUSTEXT), e.g. battery
        self.interrupted = False
        self.signals: list[str] = []
        """The signals received, in order (the first ends the orbit; see :meth:`run`)."""
        self.abandoned = False
        """A third signal came during the return: the runner exits without waiting for it."""
        self.completed_steps = 0
        self.idle_at: int | None = None
        """The step after which the policy was idle and the orbit ended; None: it never was."""
        self._action = STAY
        self._prev_view = self.rules.view
        """The view the current step started at, and what was tracked there (for its log)."""
        self._prev_tracked: np.ndarray | None = None
        self.final: dict[str, Any] | None = None
        """The vehicle's last known state: armed, landed."""
        self.rejected: list[tuple[str, str]] = []
        """Operator replies the channel refused, the first ones: (reason, excerpt)."""
        self.rejected_count = 0
        """All operator replies the channel refused."""
        self.rec: Any = None
        self.annotations: AnnotationLog | None = None
        self.resumed_at: int | None = None
        """The step a resumed flight (``config.resume``) continued from."""
        if config.resume:
            apply_progress(self, load_progress(config.out))

    # --- helpers ---

    def _where(self, step: int, view: int, pose: Pose) -> dict[str, float]:
        """The vehicle at ``view`` (see GeoOrbit.where), for the summary."""
        where = self.geo.where(view, pose.lat_deg, pose.lon_deg, pose.alt_amsl_m, pose.heading_deg)
        return {"step": step, **where}

    def _arrived(self, step: int, view: int, pose: Pose) -> None:
        """Record where the vehicle reached ``view``."""
        self.visited.append(self._where(step, view, pose))

    async def _train(self, image: np.ndarray, box: np.ndarray | None) -> None:
        """A stay's or a move's training round on the tracked box, in a worker thread."""
        with self.timings.phase("training"):
            await asyncio.to_thread(self.rules.train, image, box)
        self.training_rounds += 1

    async def _evaluate(self) -> None:
        if self.space is None:
            return
        from trainee.metrics import average_precision

        views = list(self.space.views)
        with self.timings.phase("evaluation"):
            dets = await asyncio.to_thread(self.detector.detect, views)
        self.ap = float(average_precision(dets, self.space.boxes))
        self.ap_history.append(self.ap)

    def _state(self, image: np.ndarray, dets: Detections) -> Observation:
        """The agent's observation as the environment builds it (the mission's steps: T)."""
        view84 = cv2.resize(image, (AGENT_SIZE, AGENT_SIZE), interpolation=cv2.INTER_AREA)
        rules, cfg, age = self.rules, self.config, self.tracker.age
        state = draw_state(view84, rules.tracked, dets, AGENT_SIZE / image.shape[1])
        return observation(
            state, cfg.orbit, rules.view, rules.time, cfg.steps, rules.boxed, dets, age, rules.asked
        )

    # --- the flight ---

    async def _ask(self, channel: OperatorChannel | None, step: int, frame: Frame) -> None:
        """A request: the operator's box (or "not visible") trains the detector and the tracker."""
        self.requests += 1
        if channel is None:
            self.faults.append(f"step {step}: request without an operator channel")
            return
        az = self.config.orbit.azimuth_deg(self.rules.view)
        try:
            with self.timings.phase("request"):
                answer = await channel.request(frame.image, step, az, frame.frame_id)
        except OperatorTimeout as exc:
            self.faults.append(f"step {step}: operator timeout ({exc})")
            recording.log_event(self.rec, step, f"operator silent: {exc}", "WARN")
            return
        except OperatorError as exc:
            self.faults.append(f"step {step}: operator error ({exc})")
            recording.log_event(self.rec, step, f"operator error: {exc}", "ERROR")
            return
        # The operator labelled the native frame; the trainee learns from its view of it.
        view, box = trainee_view(frame.image, answer.box, TRAINEE_SIZE)
        assert self.annotations is not None
        self.annotations.record(answer, frame.image, trainee={"size": TRAINEE_SIZE, "box": box})
        self.accepted += 1
        recording.log_event(
            self.rec,
            step,
            f"operator: visible={answer.visible} box={answer.box} in {answer.latency_s:.2f} s",
        )
        if answer.box is not None and box is None:
            text = f"the operator's box {answer.box} lies mostly outside the trainee's view"
            log.warning("step %d: %s: trained as not visible", step, text)
            recording.log_event(self.rec, step, f"{text}: trained as not visible", "WARN")
        with self.timings.phase("training"):
            await asyncio.to_thread(self.rules.answer, view, view, box)
        self.training_rounds += 1

    async def _move(self, step: int, plan: StepPlan, frame: Frame) -> None:
        """Fly to the neighbouring view; the view being left trains meanwhile, if tracked."""
        assert self.mover is not None
        async with asyncio.TaskGroup() as tg:
            if plan.box is not None:
                tg.create_task(self._train(trainee_view(frame.image)[0], plan.box))
            with self.timings.phase("moving"):
                pose = await self.mover.move_to(plan.next_view)
        self._arrived(step, plan.next_view, pose)

    async def _step(
        self,
        link: VehicleLink,
        cam: CameraSource,
        channel: OperatorChannel | None,
        step: int,
        frame: Frame,
    ) -> Frame:
        cfg, t = self.config, self.timings
        crop = SquareCrop.of(frame.image, TRAINEE_SIZE)
        image = crop.view(frame.image)
        with t.phase("detection"):
            dets = (await asyncio.to_thread(self.detector.detect, [image]))[0]
        self.rules.vet(dets)  # the environment vets at the end of its step: the same state
        self._prev_tracked = self.rules.tracked
        shown = dets.above(DETECTION_THRESHOLD)
        if channel is not None:  # for the operator console; best effort, never raises
            done = {"interactions": self.requests, "training_rounds": self.training_rounds}
            az = cfg.orbit.azimuth_deg(self.rules.view)
            native = Detections(crop.box_to_frame(shown.boxes.reshape(-1, 4)), shown.scores)
            with t.phase("status"):
                await channel.publish_status(frame.image, step, az, native, ap=self.ap, **done)
        with t.phase("decision"):
            action = int(self.policy.act(self._state(image, shown)))
        self.actions.append(ACTION_NAMES[action])
        self._action = action
        plan = self.rules.plan(action)
        trained_before = self.training_rounds
        if plan.asks:
            await self._ask(channel, step, frame)
        elif plan.moves:
            await self._move(step, plan, frame)
        elif plan.box is not None:
            await self._train(image, plan.box)
        if self.training_rounds > trained_before:
            await self._evaluate()
        with t.phase("frame_grab"):
            nxt = await self._frame_on_station(link, cam, step + 1, plan.next_view)
        with t.phase("tracker"):
            self.rules.finish(plan, trainee_view(nxt.image)[0])
        with t.phase("logging"):
            self._log_step(link, step, frame, dets, action)
        self.completed_steps = step + 1
        return nxt

    async def _frame_on_station(
        self, link: VehicleLink, cam: CameraSource, step: int, view: int
    ) -> Frame:
        """A fresh frame taken with the vehicle within the arrival gate of ``view``: a frame
        that came as it drifted out (still moving, or a wandering hover) is taken again."""
        assert self.mover is not None
        gate = self.config.link.arc.gate_m
        for _ in range(FRAME_TRIES):
            await self.mover.on_station(view)
            frame = await cam.frame(newer_than=time.time(), timeout=self.config.frame_timeout_s)
            where = self._where(step, view, link.fresh_pose())
            if where["distance_m"] <= gate:
                break
        self.framed.append(where)
        return frame

    def _log_step(
        self, link: VehicleLink, step: int, frame: Frame, dets: Detections, action: int
    ) -> None:
        """The step's native frame, with the trainee's boxes carried back onto it."""
        rec, h, w = self.rec, *frame.image.shape[:2]
        crop = SquareCrop.of(frame.image, TRAINEE_SIZE)
        gt = None if self.space is None else self.space.box(self._prev_view)
        shown = dets.above(DETECTION_THRESHOLD)
        recording.log_frame(
            rec,
            step,
            frame.received_at,
            frame.jpeg_bytes(),
            w,
            h,
            None if gt is None else crop.box_to_frame(gt),
            None if self._prev_tracked is None else crop.box_to_frame(self._prev_tracked),
            Detections(crop.box_to_frame(shown.boxes.reshape(-1, 4)), shown.scores),
        )
        pose = link.pose
        if pose is not None:
            enu = self.geo.to_enu(pose.lat_deg, pose.lon_deg, pose.alt_amsl_m)
            recording.log_vehicle(rec, step, enu, pose.heading_deg)
        text = f"step {step}: {ACTION_NAMES[action]} -> view {self.rules.view}"
        recording.log_event(rec, step, text)
        values = {
            "interactions": float(self.requests),
            "confidence": float(dets.scores.max()) if len(dets) else 0.0,
        }
        if self.ap is not None:
            values["ap"] = self.ap
        recording.log_scalars(rec, step, **values)

    async def _fly(self, link: VehicleLink, channel: OperatorChannel | None) -> None:
        cfg = self.config
        home = await link.wait_healthy()
        prepared = await prepare(link, self.geo, home, cfg.fence, cfg.mount)
        self.camera_mount, self.autopilot_fence, self.link_loss_failsafe = prepared
        recording.log_event(self.rec, 0, f"camera: {self.camera_mount}")
        async with camera_source(cfg.camera) as cam:
            first = await cam.frame(timeout=cfg.frame_timeout_s)  # pre-flight: it streams
            log.info("camera %s streams %dx%d", cfg.camera, *first.image.shape[1::-1])
            await link.arm_and_takeoff()
            await link.set_gimbal_pitch(cfg.orbit.gimbal_pitch_deg)
            with self.timings.phase("transit"):  # to the first orbit point, not an agent step
                pose = await link.goto_and_wait(self.geo.waypoint(self.rules.view))
            self._arrived(-1, self.rules.view, pose)
            await self._evaluate()
            frame = await cam.frame(newer_than=time.time(), timeout=cfg.frame_timeout_s)
            self.framed.append(self._where(0, self.rules.view, link.fresh_pose()))
            async with orbit_moves(link, self.geo, self.rules.view, cfg.link.arc) as mover:
                self.mover, self.orbit_moves = mover, mover.moves
                recording.log_event(self.rec, 0, f"orbit moves: {mover.moves}")
                log.info("orbit begins at view %d: %d steps", self.rules.view, cfg.steps)
                await self._orbit(link, cam, channel, frame)
        self.safe_state = "mission complete"
        await link.return_and_land()
        self.safe_state = "returned and landed"

    async def _orbit(
        self, link: VehicleLink, cam: CameraSource, channel: OperatorChannel | None, frame: Frame
    ) -> None:
        """The agent's steps, until the budget is spent or the policy is idle."""
        cfg = self.config
        idle = IdleWatch(self.idle_config)
        for step in range(self.completed_steps, cfg.steps):
            if self.interrupted:  # the cancellation was swallowed on its way: end here
                raise asyncio.CancelledError("Ctrl-C")
            self._prev_view, self._prev_tracked = self.rules.view, self.rules.tracked
            frame = await self._step(link, cam, channel, step, frame)
            with self.timings.phase("progress"):
                await asyncio.to_thread(save_progress, self)
            if idle.update(self._action, self._prev_tracked is not None):
                self.idle_at = step
                text = (
                    f"idle: {self.idle_config.moves} back-and-forth moves with nothing "
                    f"tracked; ending the orbit after step {step} of {cfg.steps}"
                )
                log.info(text)
                recording.log_event(self.rec, step, text)
                return

    async def _with_link(self, channel: OperatorChannel | None) -> None:
        link = VehicleLink(self.config.connect, self.config.link)
        async with link, asyncio.TaskGroup() as tg:
            watcher = tg.create_task(link.watch(), name="telemetry")
            took_over = False  # the autopilot's failsafe ended the orbit: leave it be
            try:
                await self._fly(link, channel)
            except BaseException as exc:
                # a move's TaskGroup wraps the real fault (e.g. LinkLost): record that one
                cause = leaf(exc) if isinstance(exc, BaseExceptionGroup) else exc
                if isinstance(cause, CameraTimeout | StreamError):
                    # A vehicle that died takes its camera with it: the link is the fault.
                    try:
                        link.fresh_pose()
                    except LinkLost as lost:
                        self.faults.append(f"{type(lost).__name__}: {lost} (camera: {cause})")
                        raise lost from exc
                self.faults.append(f"{type(cause).__name__}: {cause}")
                took_over = isinstance(cause, AutopilotTookOver)
                raise
            finally:
                try:
                    if self.safe_state != "returned and landed":
                        self.safe_state = "returning"
                        self.safe_state = await self._make_safe(link, took_over)
                finally:
                    landed = getattr(link.landed, "name", None)
                    self.final = {"armed": link.armed, "landed": landed}
                    self.autopilot_messages = list(link.messages)
                    watcher.cancel()

    async def _make_safe(self, link: VehicleLink, defer: bool) -> str:
        """The vehicle home and landed; only a third signal (``abandoned``) cuts it short."""
        if self.abandoned:  # it came before the return began (while leaving offboard, say)
            return ABANDONED
        making_safe = asyncio.ensure_future(link.make_safe(defer))
        try:
            return await asyncio.shield(making_safe)
        except asyncio.CancelledError:
            if not self.abandoned:
                raise
            making_safe.cancel()
            return ABANDONED

    async def run(self) -> dict[str, Any]:
        """Fly the mission. A signal (Ctrl-C, SIGTERM, SIGHUP) ends the orbit: the vehicle is
        brought home and :class:`MissionInterrupted` raised. A second one during the return is
        refused with a message; a third ends the runner at once, leaving the vehicle to its
        own failsafe, and the summary says so."""
        task = asyncio.current_task()
        assert task is not None

        def on_signal(signum: int) -> None:
            name = signal.Signals(signum).name
            self.signals.append(name)
            if len(self.signals) == 1:
                log.warning("%s: ending the orbit and bringing the vehicle home", name)
                self.interrupted = True
                task.cancel()
            elif len(self.signals) == 2:
                log.warning(
                    "%s: the vehicle is on its way home; once more leaves it to its own "
                    "failsafe (return and land by the autopilot)",
                    name,
                )
            else:
                log.error("%s: leaving the vehicle to its own failsafe", name)
                self.abandoned = True
                task.cancel()

        with interrupts(on_signal):
            try:
                return await self._run()
            except asyncio.CancelledError:
                if self.interrupted:
                    first = signal.Signals[self.signals[0]]
                    raise MissionInterrupted(first) from None
                raise

    async def _run(self) -> dict[str, Any]:
        cfg = self.config
        cfg.out.mkdir(parents=True, exist_ok=True)
        name = recording_name(cfg.out) if cfg.resume else "flight.rrd"
        self.rec = recording.open_recording(cfg.out, cfg.mission_id, name)
        self.annotations = AnnotationLog(cfg.out)  # DIR/annotations/
        ring = [self.geo.enu(v) for v in range(cfg.orbit.n_views)]
        recording.log_orbit(self.rec, ring, [0.0, 0.0, 0.0])
        try:
            if cfg.operator is None:
                warning = "no operator channel (--mqtt): every request will go unanswered"
                log.warning("%s", warning)
                recording.log_event(self.rec, 0, warning, "WARN")
                await self._with_link(None)
            else:
                async with OperatorChannel(cfg.operator) as channel:
                    try:
                        await self._with_link(channel)
                    finally:
                        self.rejected = list(channel.rejected)
                        self.rejected_count = channel.rejected_count
        except BaseExceptionGroup as group:  # the TaskGroup's: raise what actually happened
            raise leaf(group) from group
        finally:
            recording.close_recording(self.rec)
            self.write_summary()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        return {
            "mission_id": self.config.mission_id,
            "policy": self.config.policy,
            "steps": self.completed_steps,
            "steps_planned": self.config.steps,
            "resumed_at": self.resumed_at,
            "idle_at": self.idle_at,
            "actions": self.actions,
            "interactions": self.requests,
            "requests": self.requests,
            "accepted_replies": self.accepted,
            "rejected_replies": [list(r) for r in self.rejected],
            "rejected_count": self.rejected_count,
            "training_rounds": self.training_rounds,
            "boxed_views": sorted(self.rules.boxed),
            "asked_views": sorted(self.rules.asked),
            "ap": self.ap_history,
            "visited": self.visited,
            "framed": self.framed,
            "orbit_moves": self.orbit_moves,
            "timings": self.timings.summary(),
            "faults": self.faults,
            "safe_state": self.safe_state,
            "camera_mount": self.camera_mount,
            "link_loss_failsafe": self.link_loss_failsafe,
            "autopilot_fence": self.autopilot_fence,
            "autopilot_messages": self.autopilot_messages,
            "signals": self.signals,
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "final": self.final,
            "fence": asdict(self.config.fence),
        }

    def write_summary(self) -> Path:
        path = self.config.out / "summary.json"
        write_json_atomic(path, self.summary(), indent=2, default=str)
        return path
