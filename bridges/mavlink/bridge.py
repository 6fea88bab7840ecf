"""The MAVLink bridge: drive an ArduPilot Rover (real or SITL) in GUIDED mode with (v, ω).

A reader thread owns the link's life: open it (bounded), wait for the rover's HEARTBEAT, ask
for telemetry, switch to GUIDED and arm (each retried while the autopilot refuses, as ArduRover
does until its EKF uses GPS, with the reasons logged), then read and watch the heartbeat. A
vehicle silent for `silent_after_s` is reported lost and the thread reopens the link and redoes
mode and arming, for as long as the bridge runs. A second thread sends the GCS heartbeat at
1 Hz. `send` only writes one non-blocking message, so the agent's control loop never waits on
the vehicle; the rover itself stops if targets stop for 3 s.

Frames are converted at this edge (see `frames`, `telemetry`): the agent sees ENU poses in the
fleet frame anchored at `[fleet] datum`, and its ω (left positive) is sent as yaw_rate = −ω.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from typing import Any

from bridges.mavlink import connection as mav
from bridges.mavlink.frames import DEGE7, Datum, omega_to_yaw_rate
from bridges.mavlink.telemetry import PoseTracker
from bridges.schema import BridgeTable
from fleet.contract.bridge import Bridge, BridgeError, BridgeHealth, Clock, MeasuredPose

log = logging.getLogger("bridges.mavlink")

GUIDED = 15
HOLD = 4
GCS_HEARTBEAT_PERIOD_S = 1.0
PUMP_S = 0.05
MODE_TIMEOUT_S = 10.0
COMMAND_RETRY_S = 1.0
ARM_RETRY_S = 1.0
RECONNECT_PAUSE_S = 0.5
STOP_WAIT_S = 3.0
TELEMETRY_RETRY_S = 2.0


class _Closing(Exception):
    """stop() was called while the link was being prepared."""


class MavlinkBridge(Bridge):
    """One rover at `url` with MAVLink system id `system_id`."""

    def __init__(
        self,
        url: str,
        system_id: int,
        settings: BridgeTable,
        datum: Datum,
        signing_key: bytes | None = None,
        clock: Clock = time.time,
        drive: bool = True,
    ) -> None:
        """`drive` = False makes an observer: it never sets a mode, arms or sends a target, for a
        vehicle someone else drives (an external leader)."""
        self.drive = drive
        self.url = url
        self.system_id = system_id
        self.settings = settings
        self.signing_key = signing_key
        self._clock = clock
        self._tracker = PoseTracker(datum)
        self._lock = threading.Lock()
        self._link: mav.Link | None = None
        self._state = "connecting"
        self._detail = f"connecting to {url}"
        self._ready = False
        self._armed = False
        self._custom_mode: int | None = None
        self._vehicle_type: int | None = None
        self._last_heartbeat_mono: float | None = None
        self._last_message_mono = time.monotonic()
        self._last_position_mono: float | None = None
        self._acks: dict[int, int] = {}
        self._texts: collections.deque[str] = collections.deque(maxlen=100)
        self._text_count = 0
        self._signed_received = 0
        self._connects = 0
        self._lost_at_mono: float | None = None
        self._loss_reason = ""
        self.reconnect_times_s: list[float] = []
        """How long each reconnection took, from the loss being noticed to armed in GUIDED."""
        self._boot_mono = time.monotonic()
        self._closing = threading.Event()
        self._halt = threading.Event()
        self._started = threading.Event()
        self._start_error: BridgeError | None = None
        self._worker: threading.Thread | None = None
        self._heartbeat: threading.Thread | None = None

    # ----- the contract ----------------------------------------------------------------------
    def start(self) -> None:
        """Connect, reach GUIDED and arm; blocks until then (bounded) or raises BridgeError."""
        self._worker = threading.Thread(target=self._run, name=f"mavlink {self.url}", daemon=True)
        self._heartbeat = threading.Thread(target=self._beat, name=f"mavlink heartbeat {self.url}", daemon=True)
        self._worker.start()
        self._heartbeat.start()
        # connecting, GUIDED (refused for up to arm_timeout_s while the EKF starts) and arming
        bound_s = 2 * self.settings.connect_timeout_s + MODE_TIMEOUT_S + 2 * self.settings.arm_timeout_s + 5.0
        if not self._started.wait(bound_s):
            self._start_error = BridgeError(f"{self.url}: the vehicle was not ready within {bound_s:.0f} s")
        if self._start_error is not None:
            self._shutdown()
            raise self._start_error

    def send(self, v_mps: float, omega_radps: float) -> None:
        if not self.drive:
            return
        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            v_mps, omega_radps = 0.0, 0.0
        link = self._link
        if link is not None:
            link.velocity_target(self.system_id, self._boot_ms(), v_mps, omega_to_yaw_rate(omega_radps))

    def latest_pose(self) -> MeasuredPose | None:
        with self._lock:
            return self._tracker.pose()

    def health(self) -> BridgeHealth:
        now = time.monotonic()
        with self._lock:
            state, detail = self._state, self._detail
            mode = "" if self._custom_mode is None else mav.rover_mode_name(self._custom_mode)
            age_s = now - self._last_message_mono
            heard = self._last_heartbeat_mono
            if state in ("ok", "degraded") and heard is not None and now - heard > self.settings.silent_after_s:
                state, detail = "lost", f"no HEARTBEAT for {now - heard:.1f} s"  # even if the reader thread is stuck
            if state == "ok":
                problems = []
                if not self.drive:
                    pass  # an observer does not care how someone else drives
                elif self._custom_mode != GUIDED:
                    problems.append(f"mode {mode}, not GUIDED")
                if self.drive and not self._armed:
                    problems.append("disarmed")
                stale_s = max(1.0, 5.0 / self.settings.telemetry_hz)
                if self._last_position_mono is None or now - self._last_position_mono > stale_s:
                    problems.append("no position telemetry")
                if problems:
                    state, detail = "degraded", "; ".join(problems)
            extra = {
                "connects": float(self._connects),
                "signed_received": float(self._signed_received),
                "unsigned_received": float(self._link.unsigned_received if self._link is not None else 0),
            }
            return BridgeHealth(
                state, armed=self._armed, mode=mode, link_age_s=max(0.0, age_s), detail=detail, extra=extra
            )

    def stop(self) -> None:
        """Zero speed, then HOLD or disarm as `on_stop` says, then close."""
        if self._halt.is_set():
            return  # stopped already (or start failed and shut down)
        self._closing.set()
        link = self._link
        if not self.drive:
            pass  # never ours to stop
        elif link is not None and self._ready:
            for _ in range(3):
                self.send(0.0, 0.0)
                time.sleep(0.05)
            if self.settings.on_stop == "hold":
                self._finish(
                    lambda: link.command_long(self.system_id, mav.MAV_CMD_DO_SET_MODE, 1.0, float(HOLD)),
                    lambda: self._custom_mode == HOLD,
                    "HOLD",
                )
            elif self.settings.on_stop == "disarm":
                self._finish(
                    lambda: link.command_long(self.system_id, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0),
                    lambda: not self._armed,
                    "disarmed",
                )
        elif self.settings.on_stop != "none":
            log.warning("%s: vehicle not reachable at stop; it stops by itself 3 s after the last target", self.url)
        self._shutdown()
        with self._lock:
            self._state, self._detail = "lost", f"stopped (on_stop = {self.settings.on_stop})"

    # ----- what the vehicle has said -----------------------------------------------------------
    def status_texts(self) -> list[str]:
        """Every STATUSTEXT the vehicle sent (the last hundred), oldest first."""
        with self._lock:
            return list(self._texts)

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._boot_mono) * 1000.0)

    def _handle(self, message: Any) -> None:
        if message.get_srcSystem() != self.system_id:
            return
        now_mono, now_s = time.monotonic(), self._clock()
        kind = message.get_type()
        with self._lock:
            self._last_message_mono = now_mono
            if message.get_signed():
                self._signed_received += 1
            if kind == "HEARTBEAT":
                if message.autopilot == mav.MAV_AUTOPILOT_INVALID:
                    return  # a companion computer or a GCS, not the autopilot
                self._vehicle_type = message.type
                self._last_heartbeat_mono = now_mono
                self._armed = bool(message.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self._custom_mode = message.custom_mode
            elif kind == "ATTITUDE":
                self._tracker.on_attitude(now_s, message.yaw, message.yawspeed)
            elif kind == "LOCAL_POSITION_NED":
                self._tracker.on_local_position(now_s, message.x, message.y, message.vx, message.vy)
                if self._tracker.origin is not None:
                    self._last_position_mono = now_mono
            elif kind == "GLOBAL_POSITION_INT":
                self._tracker.on_global_position(
                    now_s, message.lat * DEGE7, message.lon * DEGE7, message.vx / 100.0, message.vy / 100.0
                )
                if self._tracker.origin is None:
                    self._last_position_mono = now_mono
            elif kind == "GPS_GLOBAL_ORIGIN":
                first = self._tracker.origin is None
                self._tracker.on_origin(message.latitude * DEGE7, message.longitude * DEGE7)
                if first:
                    log.info(
                        "%s: origin %.7f, %.7f; placing the vehicle by LOCAL_POSITION_NED",
                        self.url,
                        message.latitude * DEGE7,
                        message.longitude * DEGE7,
                    )
            elif kind == "COMMAND_ACK":
                self._acks[message.command] = message.result
            elif kind == "STATUSTEXT":
                text = str(message.text).rstrip("\x00").strip()
                self._texts.append(text)
                self._text_count += 1
                level = logging.WARNING if message.severity <= 4 else logging.INFO
                log.log(level, "%s says: %s", self.url, text)

    def _set_state(self, state: str, detail: str) -> None:
        with self._lock:
            self._state, self._detail = state, detail

    # ----- the reader thread -----------------------------------------------------------------
    def _pump(self, timeout_s: float) -> None:
        """Read for up to `timeout_s`; raise _Closing if stop() was called meanwhile."""
        link = self._link
        if link is None:
            raise BridgeError(f"{self.url}: link closed")
        for message in link.receive(timeout_s):
            try:
                self._handle(message)
            except (AttributeError, TypeError, ValueError) as error:  # a malformed message: skip it
                log.debug("%s: ignoring %s: %s", self.url, message.get_type(), error)
        if link.peer_closed:
            raise BridgeError(f"{self.url}: the vehicle closed the link")
        if self._closing.is_set():
            raise _Closing()

    def _wait(self, condition: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if condition():
                    return True
            if time.monotonic() >= deadline:
                return False
            self._pump(min(PUMP_S, max(0.0, deadline - time.monotonic())))

    def _run(self) -> None:
        try:
            self._serve()
        except Exception:  # a bug must not leave the bridge silently dead: health says lost
            log.exception("%s: the MAVLink reader failed", self.url)
            self._set_state("lost", "the MAVLink reader failed (see the log)")
            if not self._started.is_set():
                self._start_error = BridgeError(f"{self.url}: the MAVLink reader failed")
                self._started.set()

    def _serve(self) -> None:
        first = True
        while not self._closing.is_set():
            try:
                self._prepare()
            except _Closing:
                break
            except BridgeError as error:
                self._drop_link()
                if first:
                    self._start_error = error
                    self._started.set()
                    return
                self._set_state("lost", f"{self._loss_reason}; reconnecting: {error}")
                log.warning("%s; retrying", error)
                self._closing.wait(RECONNECT_PAUSE_S)
                continue
            if first:
                first = False
                self._started.set()
            elif self._lost_at_mono is not None:
                took_s = time.monotonic() - self._lost_at_mono
                self.reconnect_times_s.append(took_s)
                log.info("%s: reconnected and driving again %.1f s after the loss", self.url, took_s)
            self._lost_at_mono = None
            if not self._watch():
                break
            self._drop_link()

    def _prepare(self) -> None:
        """Open the link and bring the vehicle to armed in GUIDED."""
        self._ready = False
        if self._lost_at_mono is None:
            self._set_state("connecting", f"connecting to {self.url}")
        else:
            self._set_state("lost", f"{self._loss_reason}; reconnecting")
        try:
            link = mav.Link.open(self.url, self.settings.connect_timeout_s, self.signing_key)
        except mav.LinkError as error:
            raise BridgeError(str(error)) from None
        with self._lock:
            self._link = link
            self._connects += 1
            self._last_heartbeat_mono = None
            self._acks.clear()
        link.heartbeat()
        if not self._wait(lambda: self._last_heartbeat_mono is not None, self.settings.connect_timeout_s):
            hint = (
                "; is the vehicle signing with another key?"
                if link.signed
                else "; does the vehicle require signed MAVLink (a signing vehicle answers only signed senders)?"
            )
            timeout_s = self.settings.connect_timeout_s
            raise BridgeError(f"{self.url}: no HEARTBEAT from system {self.system_id} within {timeout_s:g} s{hint}")
        if self._vehicle_type != mav.MAV_TYPE_GROUND_ROVER:
            raise BridgeError(
                f"{self.url}: system {self.system_id} is MAV_TYPE {self._vehicle_type}, not a ground rover (10)"
            )
        self._set_state("connecting", "asking for telemetry, GUIDED and arming")
        self._request_telemetry(link)
        if self.drive:
            self._set_guided(link)
            self._arm(link)
        self._ready = True
        self._set_state("ok", "")
        log.info(
            "%s: %s%s",
            self.url,
            "armed in GUIDED" if self.drive else "observing (driven by someone else)",
            ", signing what it sends" if link.signed else "",
        )
        if link.signed and link.unsigned_received:
            log.warning(
                "%s: the vehicle does not sign its messages (%d unsigned so far)", self.url, link.unsigned_received
            )

    def _request_telemetry(self, link: mav.Link) -> None:
        for message_id in (mav.MSG_LOCAL_POSITION_NED, mav.MSG_ATTITUDE, mav.MSG_GLOBAL_POSITION_INT):
            link.set_message_interval(self.system_id, message_id, self.settings.telemetry_hz)
        if self._tracker.origin is None:
            link.request_message(self.system_id, mav.MSG_GPS_GLOBAL_ORIGIN)

    def _command(self, link: mav.Link, command: int, *params: float) -> int | None:
        """Send a COMMAND_LONG and wait briefly for its ack; the result, or None if none came."""
        with self._lock:
            self._acks.pop(command, None)
        link.command_long(self.system_id, command, *params)
        self._wait(lambda: command in self._acks, COMMAND_RETRY_S)
        with self._lock:
            return self._acks.get(command)

    def _set_guided(self, link: mav.Link) -> None:
        """Switch to GUIDED. A vehicle that refuses (ArduRover does, with "Flight mode change
        failed", until its EKF has a position) is asked again every second for up to
        arm_timeout_s, its reasons logged; one that never answers, for min(10 s, connect_timeout_s)."""
        started = time.monotonic()
        silent_s = min(MODE_TIMEOUT_S, self.settings.connect_timeout_s)
        refused_s = max(silent_s, self.settings.arm_timeout_s)
        result: int | None = None
        refused = False
        reported: set[str] = set()
        with self._lock:
            seen = self._text_count
        while True:
            with self._lock:
                if self._custom_mode == GUIDED:
                    return
            result = self._command(link, mav.MAV_CMD_DO_SET_MODE, 1.0, float(GUIDED))
            if self._wait(lambda: self._custom_mode == GUIDED, COMMAND_RETRY_S):
                if result is None:
                    log.info("%s: in GUIDED (its COMMAND_ACK was lost)", self.url)
                elif refused:
                    log.info("%s: in GUIDED after %.1f s of retries", self.url, time.monotonic() - started)
                return
            answer = "no COMMAND_ACK" if result is None else f"COMMAND_ACK {mav.result_name(result)}"
            if result is not None and result != mav.MAV_RESULT_ACCEPTED:
                refused = True
                reason = self._fresh_text(seen) or answer
                if reason not in reported:
                    reported.add(reason)
                    log.warning("%s: GUIDED refused (%s); retrying for up to %.0f s", self.url, reason, refused_s)
                self._set_state("connecting", f"GUIDED refused: {reason}")
            timeout_s = refused_s if refused else silent_s
            if time.monotonic() - started > timeout_s:
                raise BridgeError(
                    f"{self.url}: the vehicle did not enter GUIDED within {timeout_s:g} s ({answer}{self._last_text()})"
                )

    def _fresh_text(self, seen: int) -> str:
        """The newest STATUSTEXT about a mode change ("Flight mode change failed") among those that
        came after the `seen`-th, or ""."""
        with self._lock:
            fresh = min(self._text_count - seen, len(self._texts))
            recent = list(self._texts)[len(self._texts) - fresh :]
        return next((t for t in reversed(recent) if "mode" in t.lower()), "")

    def _last_text(self) -> str:
        with self._lock:
            return f"; it said {self._texts[-1]!r}" if self._texts else ""

    def _arm(self, link: mav.Link) -> None:
        """Arm, retrying every ARM_RETRY_S while the autopilot refuses, for up to arm_timeout_s.
        The reason (a "PreArm: ..." STATUSTEXT) may come before or after the refusing ack."""
        started = time.monotonic()
        deadline = started + self.settings.arm_timeout_s
        with self._lock:
            seen = self._text_count
        reported: set[str] = set()
        while True:
            with self._lock:
                if self._armed:
                    return
            result = self._command(link, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            if self._wait(lambda: self._armed, ARM_RETRY_S):
                if time.monotonic() - started > 1.5:
                    log.info("%s: armed after %.1f s of retries", self.url, time.monotonic() - started)
                return
            with self._lock:
                fresh = min(self._text_count - seen, len(self._texts))
                recent = list(self._texts)[len(self._texts) - fresh :]
            reasons = [t for t in recent if "arm" in t.lower()]
            answer = "no COMMAND_ACK" if result is None else f"COMMAND_ACK {mav.result_name(result)}"
            reason = reasons[-1] if reasons else answer
            if reason not in reported:
                reported.add(reason)
                log.warning(
                    "%s: arming refused (%s); retrying for up to %.0f s", self.url, reason, self.settings.arm_timeout_s
                )
            self._set_state("connecting", f"arming refused: {reason}")
            if time.monotonic() > deadline:
                raise BridgeError(
                    f"{self.url}: the vehicle refused to arm for {self.settings.arm_timeout_s:g} s: {reason}"
                )

    def _watch(self) -> bool:
        """Read until the vehicle falls silent (True: reconnect) or the bridge halts (False)."""
        next_retry = time.monotonic() + TELEMETRY_RETRY_S
        link = self._link
        while not self._halt.is_set():
            closed = ""
            try:
                self._pump(PUMP_S)
            except _Closing:
                pass  # stop() is sending its last commands; keep reading until it halts us
            except BridgeError as error:
                closed = str(error)
            now = time.monotonic()
            with self._lock:
                heard = self._last_heartbeat_mono
                position = self._last_position_mono
            silent_s = now - (heard if heard is not None else now)
            if closed or silent_s > self.settings.silent_after_s:
                if self._closing.is_set():
                    return False
                self._lost_at_mono = now
                self._ready = False
                self._loss_reason = closed or f"no HEARTBEAT from {self.url} for {silent_s:.1f} s"
                detail = f"{self._loss_reason}; reconnecting"
                self._set_state("lost", detail)
                log.warning("%s", detail)
                return True
            if link is not None and now >= next_retry:
                next_retry = now + TELEMETRY_RETRY_S
                stale = position is None or now - position > TELEMETRY_RETRY_S
                if stale or self._tracker.origin is None:
                    self._request_telemetry(link)
        return False

    def _beat(self) -> None:
        while not self._halt.wait(GCS_HEARTBEAT_PERIOD_S if self._link is not None else 0.1):
            link = self._link
            if link is not None:
                link.heartbeat()

    def _finish(self, command: Any, done: Any, what: str) -> None:
        deadline = time.monotonic() + STOP_WAIT_S
        while time.monotonic() < deadline:
            command()
            step_deadline = min(deadline, time.monotonic() + 0.5)
            while time.monotonic() < step_deadline:
                with self._lock:
                    if done():
                        log.info("%s: stopped, %s", self.url, what)
                        return
                time.sleep(0.02)
        log.warning("%s: the vehicle did not confirm %s within %.0f s", self.url, what, STOP_WAIT_S)

    def _drop_link(self) -> None:
        with self._lock:
            link, self._link = self._link, None
        if link is not None:
            link.close()

    def _shutdown(self) -> None:
        self._closing.set()
        self._halt.set()
        for thread in (self._worker, self._heartbeat):
            if thread is not None and thread is not threading.current_thread():
                thread.join(timeout=5.0)
        self._drop_link()
