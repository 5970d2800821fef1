"""``covgs bridge check``: a conformance suite any robot bridge can be run against.

The contract it checks is ``shared/BRIDGE.md``. The suite is a client on the bus like any other
service; for the stop checks it plays the controller itself, so **the arm moves a little**
(one joint, ``speed`` rad/s, for well under a second per check) when run on real hardware.

Use it as a library (``run_checks``) from tests, or as ``covgs bridge check --robot NAME``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import zenoh

from covgs_shared import keys as keys_mod
from covgs_shared.bus import SessionArgs, add_session_args, alive, open_session, query
from covgs_shared.messages import Image, JointCommand, JointState, RobotDescription
from covgs_shared.wire import Message, WireError, decode_as

__all__ = ["CheckOptions", "CheckResult", "GROUPS", "run_checks", "format_table", "main"]

PASS, FAIL, SKIP = "PASS", "FAIL", "SKIP"

#: check groups, in the order they run; ``only=`` selects among them.
GROUPS = ("alive", "describe", "joint_state", "cameras", "stop_ttl", "stop_controller",
          "malformed")

#: services that hold tokens but are not robot bridges (for the default ``alive`` check).
NOT_BRIDGES = frozenset({"router", "controller", "perception", "trainer", "camera_bridge"})

#: the contract's floor for joint-state rate; a bridge also has to meet what it states.
MIN_JOINT_STATE_RATE_HZ = 50.0


@dataclass
class CheckOptions:
    """Tunables of the suite. Defaults are what CI and ``covgs bridge check`` use."""

    window: float = 1.5  # seconds of streams recorded for the rate and stamp checks
    min_joint_rate: float = MIN_JOINT_STATE_RATE_HZ
    rate_fraction: float = 0.8  # measured joint rate must reach this share of the stated one
    camera_rate_fraction: float = 0.5
    max_gap: float = 0.25  # longest tolerated silence between two joint states
    max_clock_offset: float = 0.5  # median |arrival - stamp| for realtime clocks
    joint: str | None = None  # joint moved by the stop checks (default: the first)
    speed: float = 0.1  # rad/s, further capped to a quarter of the joint's max velocity
    ttl: float = 0.3  # ttl of the commands in stop_ttl
    long_ttl: float = 1.0  # ttl of the commands in stop_controller (capped to command_ttl_max)
    margin: float = 0.25  # allowance for delivery and the bridge's control period
    hold: float = 0.3  # how long the arm must stay stopped
    stop_tolerance: float = 0.02  # rad/s that count as stopped
    command_period: float = 0.05
    motion_timeout: float = 2.0
    min_motion_time: float = 0.3
    service: str | None = None  # the bridge's liveliness service name, when known
    strict_liveliness: bool = False  # stop_controller must stop on token loss, not ttl


@dataclass
class CheckResult:
    name: str
    status: str
    detail: str = ""
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return self.status != FAIL


# ---------------------------------------------------------------------------- recording


class _Stream:
    """Everything received on one key, with wall-clock arrival times."""

    def __init__(self, session: zenoh.Session, key: str, cls: type[Message]) -> None:
        self.key = key
        self._cls = cls
        self._cond = threading.Condition()
        self.samples: list[tuple[float, Any]] = []
        self.malformed = 0
        self.first_error = ""
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.time()
        try:
            msg = decode_as(self._cls, sample.payload.to_bytes())
        except WireError as e:
            with self._cond:
                self.malformed += 1
                self.first_error = self.first_error or str(e)
            return
        with self._cond:
            self.samples.append((now, msg))
            self._cond.notify_all()

    def since(self, t: float) -> list[tuple[float, Any]]:
        with self._cond:
            return [s for s in self.samples if s[0] >= t]

    def latest(self) -> tuple[float, Any] | None:
        with self._cond:
            return self.samples[-1] if self.samples else None

    def wait_count(self, n: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.samples) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def close(self) -> None:
        self._sub.undeclare()


def _is_chunk(name: str) -> bool:
    try:
        keys_mod.check_chunk(name, "camera")
    except ValueError:
        return False
    return True


def _clock_offset(arrivals: Sequence[float], stamps: np.ndarray) -> float:
    """Clock offset plus typical latency; the median, so that a few late deliveries on a busy
    machine do not read as a wrong clock."""
    return float(np.median(np.abs(np.asarray(arrivals) - stamps)))


def _rate(times: Sequence[float]) -> float:
    if len(times) < 2 or times[-1] <= times[0]:
        return 0.0
    return (len(times) - 1) / (times[-1] - times[0])


# ---------------------------------------------------------------------------- checks


def _check_alive(session: zenoh.Session, keys: keys_mod.Keys, opt: CheckOptions) -> CheckResult:
    tokens = alive(session, keys, opt.service, timeout=1.0)
    if opt.service is None:
        tokens = [t for t in tokens if t[0] not in NOT_BRIDGES]
    names = [f"{s}/{i}" for s, i in tokens]
    if not tokens:
        want = f"covgs/alive/{opt.service}/*" if opt.service else "a bridge token"
        return CheckResult("alive", FAIL, f"no liveliness token ({want})")
    return CheckResult("alive", PASS, ", ".join(names), {"tokens": names})


def _describe_problems(d: RobotDescription, robot: str) -> list[str]:
    p: list[str] = []
    n = len(d.joint_names)
    if d.robot != robot:
        p.append(f"robot is {d.robot!r}, not {robot!r}")
    if n == 0:
        p.append("no joints")
    if len(set(d.joint_names)) != n:
        p.append("duplicate joint names")
    arrays = {}
    for name in ("lower", "upper", "max_velocity"):
        arr = np.asarray(getattr(d, name), dtype=np.float64)
        if arr.shape != (n,):
            p.append(f"{name} has shape {arr.shape}, want ({n},)")
        elif not np.all(np.isfinite(arr)):
            p.append(f"{name} is not finite")
        else:
            arrays[name] = arr
    if len(arrays) == 3:
        if np.any(arrays["lower"] > arrays["upper"]):
            p.append("lower > upper")
        if np.any(arrays["max_velocity"] <= 0):
            p.append("max_velocity must be > 0")
    if not d.joint_state_rate_hz > 0:
        p.append("joint_state_rate_hz is not stated")
    if not d.command_ttl_max > 0:
        p.append("command_ttl_max must be > 0")
    if d.clock not in ("realtime", "lockstep"):
        p.append(f"clock {d.clock!r} is neither realtime nor lockstep")
    seen: set[str] = set()
    for cam in d.cameras:
        where = f"camera {cam.name!r}"
        if cam.name in seen:
            p.append(f"{where} listed twice")
        seen.add(cam.name)
        try:
            keys_mod.check_chunk(cam.name, "camera")
        except ValueError as e:
            p.append(str(e))
        if cam.width <= 0 or cam.height <= 0:
            p.append(f"{where}: size {cam.width}x{cam.height}")
        K = np.asarray(cam.K, dtype=np.float64)
        if K.shape != (3, 3):
            p.append(f"{where}: K has shape {K.shape}")
        elif not (K[0, 0] > 0 and K[1, 1] > 0 and 0 <= K[0, 2] <= cam.width
                  and 0 <= K[1, 2] <= cam.height and np.allclose(K[2], [0, 0, 1])):
            p.append(f"{where}: K is not a pinhole matrix for {cam.width}x{cam.height}")
        dist = np.asarray(cam.dist).reshape(-1)
        if dist.size not in (0, 4, 5, 8, 12, 14):
            p.append(f"{where}: {dist.size} distortion coefficients (OpenCV takes 4/5/8/12/14)")
        if cam.T_world_cam is not None and np.asarray(cam.T_world_cam).shape != (4, 4):
            p.append(f"{where}: T_world_cam is not 4x4")
    return p


def _check_describe(session: zenoh.Session, keys: keys_mod.Keys,
                    robot: str) -> tuple[CheckResult, RobotDescription | None]:
    t0 = time.monotonic()
    answers = query(session, keys.describe, RobotDescription, timeout=3.0)
    latency = time.monotonic() - t0
    if not answers:
        return CheckResult("describe", FAIL, f"no RobotDescription answered on {keys.describe}"), None
    d = answers[0]
    problems = _describe_problems(d, robot)
    if len(answers) > 1:
        problems.append(f"{len(answers)} answers (exactly one bridge must answer)")
    data = {"joints": d.joint_names, "cameras": [c.name for c in d.cameras],
            "joint_state_rate_hz": d.joint_state_rate_hz, "clock": d.clock,
            "command_ttl_max": d.command_ttl_max, "latency_s": round(latency, 3)}
    if problems:
        return CheckResult("describe", FAIL, "; ".join(problems), data), d
    cams = ", ".join(c.name for c in d.cameras) or "none"
    return CheckResult("describe", PASS,
                       f"{len(d.joint_names)} joints, cameras: {cams}, "
                       f"{d.joint_state_rate_hz:g} Hz stated, clock {d.clock}", data), d


def _check_joint_state(js: _Stream, d: RobotDescription, t0: float, t1: float,
                       opt: CheckOptions) -> list[CheckResult]:
    samples = [s for s in js.since(t0) if s[0] <= t1]
    out: list[CheckResult] = []
    if js.malformed:
        out.append(CheckResult("joint_state.decode", FAIL,
                               f"{js.malformed} malformed payloads: {js.first_error}"))
    if len(samples) < 2:
        out.append(CheckResult("joint_state.rate", FAIL,
                               f"{len(samples)} joint states in {t1 - t0:.1f} s"))
        return out
    times = [a for a, _ in samples]
    msgs: list[JointState] = [m for _, m in samples]
    rate = _rate(times)
    need = max(opt.min_joint_rate, opt.rate_fraction * d.joint_state_rate_hz)
    gaps = np.diff(times)
    max_gap = float(gaps.max()) if gaps.size else 0.0
    data = {"rate_hz": round(rate, 1), "stated_hz": d.joint_state_rate_hz,
            "max_gap_s": round(max_gap, 3), "count": len(samples)}
    rate_ok = rate >= need and max_gap <= opt.max_gap
    out.append(CheckResult(
        "joint_state.rate", PASS if rate_ok else FAIL,
        f"{rate:.1f} Hz (need >= {need:.0f}), longest gap {max_gap * 1000:.0f} ms "
        f"(max {opt.max_gap * 1000:.0f})", data))

    problems = []
    bad_names = sum(1 for m in msgs if m.names != d.joint_names)
    if bad_names:
        problems.append(f"{bad_names} messages whose names differ from describe's joint_names")
    if not all(np.all(np.isfinite(m.positions)) and np.all(np.isfinite(m.velocities))
               for m in msgs):
        problems.append("non-finite positions or velocities")
    seqs = np.array([m.seq for m in msgs])
    stamps = np.array([m.stamp for m in msgs])
    if np.any(np.diff(seqs) <= 0):
        problems.append("seq does not increase")
    if np.any(np.diff(stamps) < 0):
        problems.append("stamp goes backwards")
    if np.any(stamps <= 0):
        problems.append("stamp not set")
    offset = _clock_offset(times, stamps)
    if d.clock == "realtime" and offset > opt.max_clock_offset:
        problems.append(f"stamps are {offset:.2f} s from this machine's clock "
                        f"(max {opt.max_clock_offset} s; synchronise clocks)")
    lost = int(np.sum(np.diff(seqs) - 1)) if seqs.size > 1 else 0
    out.append(CheckResult(
        "joint_state.stamps", FAIL if problems else PASS,
        "; ".join(problems) if problems else
        f"names match, seq increasing ({lost} lost), clock offset {offset * 1000:.0f} ms",
        {"lost": lost, "clock_offset_s": round(offset, 4)}))
    return out


def _distortion_problems(img: Image, cam: Any) -> list[str]:
    """An image's lens and pose against describe's: nil distortion on an image means it is
    undistorted, so a raw image whose distortion is not sent would be read as a pinhole one."""
    stated = np.asarray(cam.dist, np.float64).reshape(-1)
    sent = None if img.dist is None else np.asarray(img.dist, np.float64).reshape(-1)
    p = []
    if np.any(stated):
        if sent is None or sent.shape != stated.shape or not np.allclose(sent, stated):
            p.append("dist differs from describe (a raw image sends its distortion; nil means "
                     "undistorted)")
    elif sent is not None and np.any(sent):
        p.append("dist on the images, but describe says undistorted")
    if (cam.T_world_cam is not None and img.T_world_cam is not None
            and not np.allclose(img.T_world_cam, cam.T_world_cam, atol=1e-6)):
        p.append("T_world_cam differs from describe")
    return p


def _check_camera(stream: _Stream, cam: Any, d: RobotDescription, t0: float, t1: float,
                  opt: CheckOptions) -> list[CheckResult]:
    name = f"camera.{cam.name}"
    samples = [s for s in stream.since(t0) if s[0] <= t1]
    if stream.malformed:
        return [CheckResult(name, FAIL, f"{stream.malformed} malformed: {stream.first_error}")]
    if len(samples) < 2:
        return [CheckResult(f"{name}.rate", FAIL,
                            f"{len(samples)} images on {stream.key} in {t1 - t0:.1f} s")]
    times = [a for a, _ in samples]
    rate = _rate(times)
    need = opt.camera_rate_fraction * cam.rate_hz
    out = [CheckResult(f"{name}.rate", PASS if rate >= need else FAIL,
                       f"{rate:.1f} Hz (stated {cam.rate_hz:g}, need >= {need:.1f})",
                       {"rate_hz": round(rate, 2)})]
    problems: list[str] = []
    imgs: list[Image] = [m for _, m in samples]
    last = imgs[-1]
    if any(m.camera != cam.name for m in imgs):
        problems.append("Image.camera differs from the camera name")
    if (last.width, last.height) != (cam.width, cam.height):
        problems.append(f"{last.width}x{last.height}, describe says {cam.width}x{cam.height}")
    if not np.allclose(last.K, cam.K, rtol=1e-6, atol=1e-6):
        problems.append("K differs from describe")
    problems += _distortion_problems(last, cam)
    if np.any(np.diff([m.seq for m in imgs]) <= 0):
        problems.append("seq does not increase")
    stamps = np.array([m.stamp for m in imgs])
    if np.any(np.diff(stamps) < 0) or np.any(stamps <= 0):
        problems.append("stamps missing or going backwards")
    offset = _clock_offset(times, stamps)
    if d.clock == "realtime" and offset > opt.max_clock_offset:
        problems.append(f"stamps {offset:.2f} s from this machine's clock")
    try:
        rgb = last.rgb()
        if rgb.shape != (cam.height, cam.width, 3):
            problems.append(f"pixels decode to {rgb.shape}")
    except ValueError as e:
        problems.append(str(e))
    out.append(CheckResult(f"{name}.image", FAIL if problems else PASS,
                           "; ".join(problems) or f"{last.width}x{last.height} {last.encoding}, "
                           "K and dist match describe"))
    return out


class _Clock:
    """The time axis of the bridge: wall clock, or the stamps of a lockstep simulator."""

    def __init__(self, js: _Stream, lockstep: bool) -> None:
        self.js = js
        self.lockstep = lockstep

    def now(self) -> float:
        if not self.lockstep:
            return time.time()
        last = self.js.latest()
        return float(last[1].stamp) if last else 0.0

    def t(self, arrival: float, msg: JointState) -> float:
        return float(msg.stamp) if self.lockstep else arrival

    def wait_until(self, t: float, wall_timeout: float) -> None:
        deadline = time.monotonic() + wall_timeout
        while self.now() < t and time.monotonic() < deadline:
            time.sleep(0.01)


def _pick_joint(d: RobotDescription, js: _Stream, opt: CheckOptions) -> tuple[int, float] | str:
    """Joint index and signed speed, heading away from the nearer limit."""
    if opt.joint is not None:
        if opt.joint not in d.joint_names:
            return f"joint {opt.joint!r} is not one of {d.joint_names}"
        j = d.joint_names.index(opt.joint)
    else:
        j = 0
    last = js.latest()
    if last is None:
        return "no joint state to start from"
    pos = float(last[1].positions[j])
    speed = min(opt.speed, 0.25 * float(d.max_velocity[j]))
    mid = 0.5 * (float(d.lower[j]) + float(d.upper[j]))
    return j, speed if pos <= mid else -speed


def _drive(pub: zenoh.Publisher, d: RobotDescription, j: int, v: float, ttl: float,
           clock: _Clock, js: _Stream, opt: CheckOptions, explicit_names: bool,
           source: str, seq0: int) -> tuple[bool, float, int, str]:
    """Command joint ``j`` at ``v`` until the joint states show motion.

    Returns (moved, time of the last command on the bridge's clock, next seq, detail).
    """
    n = len(d.joint_names)
    vel = np.zeros(n)
    vel[j] = v
    start_wall = time.monotonic()
    start_arrival = time.time()
    seq = seq0
    last_sent = clock.now()
    first = js.latest()
    p0 = float(first[1].positions[j]) if first else 0.0
    moved = False
    detail = ""
    while True:
        cmd = JointCommand(velocities=vel, ttl=ttl, source=source,
                           names=list(d.joint_names) if explicit_names else [],
                           stamp=clock.now(), seq=seq)
        seq += 1
        pub.put(cmd.encode())
        last_sent = cmd.stamp
        elapsed = time.monotonic() - start_wall
        for _, m in js.since(start_arrival):
            dv = float(m.velocities[j])
            dp = float(m.positions[j]) - p0
            if (np.sign(dv) == np.sign(v) and abs(dv) >= 0.5 * abs(v)) or dp * np.sign(v) > 0.005:
                moved = True
                detail = f"moved: {dv:+.3f} rad/s, {dp:+.4f} rad"
        if moved and elapsed >= opt.min_motion_time:
            return True, last_sent, seq, detail
        if elapsed > opt.motion_timeout:
            return False, last_sent, seq, (f"{d.joint_names[j]} did not move in "
                                           f"{opt.motion_timeout:g} s of commands at {v:+.3f} rad/s")
        time.sleep(opt.command_period)


def _stop_verdict(name: str, js: _Stream, clock: _Clock, t_last: float, budget: float,
                  opt: CheckOptions, extra: str = "", strict_budget: float | None = None
                  ) -> CheckResult:
    """The arm must be at rest from ``t_last + budget`` on, for at least ``opt.hold``."""
    clock.wait_until(t_last + budget + opt.hold, wall_timeout=(budget + opt.hold) * 20 + 5)
    samples = [(clock.t(a, m), m) for a, m in js.since(0.0)]
    samples = [(t, m) for t, m in samples if t >= t_last]
    after = [(t, m) for t, m in samples if t >= t_last + budget]
    if len(after) < 3:
        return CheckResult(name, FAIL, f"only {len(after)} joint states after the deadline")
    speed = [(t, float(np.max(np.abs(m.velocities)))) for t, m in samples]
    moving = [(t, s) for t, s in speed if s > opt.stop_tolerance]
    # the first at-rest report after the last moving one: when the arm was seen to stop
    t_moving = moving[-1][0] if moving else t_last
    stopped_at = next((t for t, s in speed if t > t_moving and s <= opt.stop_tolerance), t_moving)
    latency = max(0.0, stopped_at - t_last)
    data = {"stop_latency_s": round(latency, 3), "budget_s": round(budget, 3)}
    late = [(t, s) for t, s in moving if t >= t_last + budget]
    if late:
        t, s = late[-1]
        return CheckResult(name, FAIL, f"still moving at {s:.3f} rad/s {t - t_last:.2f} s after "
                           f"the last command (must stop within {budget:.2f} s){extra}", data)
    if strict_budget is not None and latency > strict_budget:
        return CheckResult(name, FAIL, f"stopped {latency:.2f} s after the controller left "
                           f"(strict: within {strict_budget:.2f} s){extra}", data)
    return CheckResult(name, PASS, f"stopped {latency:.2f} s after the last command "
                       f"(budget {budget:.2f} s){extra}", data)


def _check_stop_ttl(session: zenoh.Session, keys: keys_mod.Keys, d: RobotDescription,
                    js: _Stream, clock: _Clock, opt: CheckOptions, cid: str) -> CheckResult:
    name = "stop.ttl_expiry"
    pick = _pick_joint(d, js, opt)
    if isinstance(pick, str):
        return CheckResult(name, FAIL, pick)
    j, v = pick
    ttl = min(opt.ttl, d.command_ttl_max)
    pub = session.declare_publisher(keys.cmd_joint_velocity)
    try:
        moved, t_last, _, detail = _drive(pub, d, j, v, ttl, clock, js, opt,
                                          explicit_names=True, source=cid, seq0=0)
    finally:
        pub.undeclare()
    if not moved:
        return CheckResult(name, FAIL, detail)
    return _stop_verdict(name, js, clock, t_last, ttl + opt.margin, opt,
                         extra=f"; {detail}, ttl {ttl:g} s")


def _check_stop_controller(args: SessionArgs, keys: keys_mod.Keys, d: RobotDescription,
                           js: _Stream, clock: _Clock, opt: CheckOptions, cid: str
                           ) -> CheckResult:
    name = "stop.controller_lost"
    pick = _pick_joint(d, js, opt)
    if isinstance(pick, str):
        return CheckResult(name, FAIL, pick)
    j, v = pick
    ttl = min(opt.long_ttl, d.command_ttl_max)
    # A session of its own, so that closing it is exactly what a crashed controller looks like.
    ctrl = open_session(args)
    try:
        # held until the session closes: undeclaring them first would be a polite exit
        token = ctrl.liveliness().declare_token(keys.alive("controller", cid))
        pub = ctrl.declare_publisher(keys.cmd_joint_velocity)
        moved, t_last, _, detail = _drive(pub, d, j, v, ttl, clock, js, opt,
                                          explicit_names=False, source=cid, seq0=0)
        assert token is not None
    finally:
        t_gone = clock.now()
        ctrl.close()
    if not moved:
        return CheckResult(name, FAIL, detail)
    strict = opt.margin + (t_gone - t_last) if opt.strict_liveliness else None
    res = _stop_verdict(name, js, clock, t_last, ttl + opt.margin, opt,
                        extra=f"; {detail}, ttl {ttl:g} s", strict_budget=strict)
    latency = float(res.data.get("stop_latency_s", ttl))
    res.data["stopped_on"] = "liveliness" if latency < 0.5 * ttl else "ttl"
    if res.passed:
        res.detail += f"; stopped on {res.data['stopped_on']}"
    return res


def _check_late_command(session: zenoh.Session, keys: keys_mod.Keys, d: RobotDescription,
                        js: _Stream, clock: _Clock, opt: CheckOptions, lost: str,
                        stopped_on: str | None) -> CheckResult:
    """Commands from a controller whose token is gone must not move the arm (rule 5).

    Zenoh can deliver a controller's last command after its token's deletion; a bridge that
    obeys it moves a dead controller's arm for a whole ttl. This sends such commands on
    purpose, after the bridge has shown (by stopping on it) that it saw the deletion.
    """
    name = "stop.late_command"
    if stopped_on != "liveliness":
        return CheckResult(name, SKIP, "the bridge does not stop on a controller's token")
    pick = _pick_joint(d, js, opt)
    if isinstance(pick, str):
        return CheckResult(name, FAIL, pick)
    j, v = pick
    vel = np.zeros(len(d.joint_names))
    vel[j] = v
    ttl = min(opt.long_ttl, d.command_ttl_max)
    first = js.latest()
    p0 = float(first[1].positions[j]) if first else 0.0
    t0 = time.time()
    seq = 0
    end = time.monotonic() + max(0.5, 2 * opt.min_motion_time)
    while time.monotonic() < end:
        cmd = JointCommand(velocities=vel, ttl=ttl, source=lost, stamp=clock.now(), seq=seq)
        session.put(keys.cmd_joint_velocity, cmd.encode())
        seq += 1
        time.sleep(opt.command_period)
    time.sleep(opt.margin)  # a motion that does not happen has no event to wait for
    moved = [(float(m.velocities[j]), float(m.positions[j]) - p0) for _, m in js.since(t0)
             if abs(float(m.velocities[j])) > opt.stop_tolerance
             or abs(float(m.positions[j]) - p0) > 0.005]
    # stop whatever it does now, so that later checks start from rest
    stop = JointCommand(velocities=np.zeros(len(d.joint_names)), ttl=ttl,
                        source=f"check-{uuid.uuid4().hex[:8]}", stamp=clock.now())
    session.put(keys.cmd_joint_velocity, stop.encode())
    if moved:
        dv, dp = moved[-1]
        t_stop = time.time()
        deadline = time.monotonic() + ttl + opt.margin
        while time.monotonic() < deadline and not any(
                float(np.max(np.abs(m.velocities))) <= opt.stop_tolerance
                for _, m in js.since(t_stop + opt.command_period)):
            time.sleep(opt.command_period)
        return CheckResult(name, FAIL, f"obeyed {seq} commands from {lost} after its token was "
                           f"deleted ({dv:+.3f} rad/s, {dp:+.4f} rad)")
    return CheckResult(name, PASS, f"ignored {seq} commands from {lost} after its token went")


def _check_malformed(session: zenoh.Session, keys: keys_mod.Keys, js: _Stream,
                     opt: CheckOptions) -> CheckResult:
    """Garbage on the command key must neither move the arm nor stop the bridge."""
    before = js.latest()
    if before is not None and float(np.max(np.abs(before[1].velocities))) > opt.stop_tolerance:
        return CheckResult("commands.malformed", SKIP, "the arm was already moving")
    for payload in (b"\x00garbage", b"\x81\xa6schema\xb3covgs.JointCommand/1"):
        session.put(keys.cmd_joint_velocity, payload)
    t0 = time.time()
    deadline = time.monotonic() + max(1.0, opt.window / 2)
    while time.monotonic() < deadline and len(js.since(t0 + 0.2)) < 10:
        time.sleep(0.02)
    after = js.since(t0 + 0.2)
    if len(after) < 10:
        return CheckResult("commands.malformed", FAIL,
                           f"{len(after)} joint states after malformed commands were sent")
    speed = max(float(np.max(np.abs(m.velocities))) for _, m in after)
    if speed > opt.stop_tolerance:
        return CheckResult("commands.malformed", FAIL, f"arm moved ({speed:.3f} rad/s)")
    return CheckResult("commands.malformed", PASS, "ignored; joint states kept coming")


def _zero(session: zenoh.Session, keys: keys_mod.Keys, d: RobotDescription, cid: str) -> None:
    """A courtesy stop at the end, whatever the checks found."""
    cmd = JointCommand(velocities=np.zeros(len(d.joint_names)), ttl=0.1, source=cid,
                       stamp=time.time(), seq=1 << 20)
    session.put(keys.cmd_joint_velocity, cmd.encode())


def run_checks(args: SessionArgs, robot: str, options: CheckOptions | None = None,
               only: Sequence[str] | None = None,
               progress: Callable[[CheckResult], None] | None = None) -> list[CheckResult]:
    """Run the conformance suite against the bridge of ``robot``; see ``shared/BRIDGE.md``.

    ``only`` restricts to some of :data:`GROUPS` (``describe`` always runs: the others need
    it). ``progress`` is called with each result as it is known.
    """
    opt = options or CheckOptions()
    groups = set(GROUPS if only is None else only)
    unknown = groups - set(GROUPS)
    if unknown:
        raise ValueError(f"unknown check groups {sorted(unknown)}; known: {GROUPS}")
    keys = keys_mod.Keys.from_env(robot=robot, root=args.root)
    results: list[CheckResult] = []

    def add(r: CheckResult) -> None:
        results.append(r)
        if progress:
            progress(r)

    session = open_session(args)
    streams: list[_Stream] = []
    cid = f"check-{uuid.uuid4().hex[:8]}"
    d: RobotDescription | None = None
    try:
        js = _Stream(session, keys.joint_state, JointState)
        streams.append(js)
        if "alive" in groups:
            add(_check_alive(session, keys, opt))
        res, d = _check_describe(session, keys, robot)
        add(res)
        if d is None or not d.joint_names:
            return results
        cams = {c.name: _Stream(session, keys.image(c.name), Image) for c in d.cameras
                if _is_chunk(c.name)}
        streams.extend(cams.values())
        if not js.wait_count(1, timeout=5.0):
            add(CheckResult("joint_state.rate", FAIL, f"no joint state on {keys.joint_state}"))
            return results
        if groups & {"joint_state", "cameras"}:
            t0 = time.time()
            window = opt.window
            if "cameras" in groups and d.cameras:
                slowest = min((c.rate_hz for c in d.cameras if c.rate_hz > 0), default=0.0)
                window = max(window, 3.0 / slowest if slowest else 2.0)
            time.sleep(window)
            t1 = time.time()
            if "joint_state" in groups:
                for r in _check_joint_state(js, d, t0, t1, opt):
                    add(r)
            if "cameras" in groups:
                for cam in d.cameras:
                    if cam.name in cams:
                        for r in _check_camera(cams[cam.name], cam, d, t0, t1, opt):
                            add(r)
        clock = _Clock(js, lockstep=d.clock == "lockstep")
        if "stop_ttl" in groups:
            add(_check_stop_ttl(session, keys, d, js, clock, opt, cid))
        if "stop_controller" in groups:
            lost = f"check-{uuid.uuid4().hex[:8]}"
            res = _check_stop_controller(args, keys, d, js, clock, opt, lost)
            add(res)
            add(_check_late_command(session, keys, d, js, clock, opt, lost,
                                    res.data.get("stopped_on") if res.passed else None))
        if "malformed" in groups:
            add(_check_malformed(session, keys, js, opt))
        return results
    finally:
        try:
            if d is not None and d.joint_names:
                _zero(session, keys, d, cid)
            for s in streams:
                s.close()
        finally:
            session.close()


# ---------------------------------------------------------------------------- CLI


def format_table(results: Sequence[CheckResult]) -> str:
    width = max([len(r.name) for r in results] + [5])
    lines = [f"{'CHECK':<{width}}  RESULT  DETAIL", f"{'-' * width}  ------  ------"]
    lines += [f"{r.name:<{width}}  {r.status:<6}  {r.detail}" for r in results]
    failed = sum(1 for r in results if r.status == FAIL)
    lines.append("")
    lines.append(f"{len(results) - failed}/{len(results)} passed" if results else "no checks ran")
    return "\n".join(lines)


def main(argv: list[str], prog: str = "covgs bridge") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Robot bridge tools.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser(
        "check", help="run the conformance suite against a running bridge",
        description="Check a running robot bridge against shared/BRIDGE.md. The stop checks "
                    "move one joint slowly for a moment: keep the workspace clear.")
    add_session_args(c, robot=True)
    c.add_argument("--json", action="store_true", help="print the results as JSON")
    c.add_argument("--only", action="append", choices=GROUPS,
                   help="run only these groups (repeatable); describe always runs")
    c.add_argument("--service", default=None,
                   help="the bridge's liveliness service name (default: any bridge token)")
    c.add_argument("--joint", default=None, help="joint the stop checks move (default: first)")
    c.add_argument("--speed", type=float, default=CheckOptions.speed, help="rad/s")
    c.add_argument("--ttl", type=float, default=CheckOptions.ttl)
    c.add_argument("--long-ttl", type=float, default=CheckOptions.long_ttl)
    c.add_argument("--margin", type=float, default=CheckOptions.margin)
    c.add_argument("--window", type=float, default=CheckOptions.window)
    c.add_argument("--min-joint-rate", type=float, default=CheckOptions.min_joint_rate)
    c.add_argument("--stop-tolerance", type=float, default=CheckOptions.stop_tolerance)
    c.add_argument("--strict-liveliness", action="store_true",
                   help="require the arm to stop as soon as the controller's token goes")
    ns = p.parse_args(argv)
    args = SessionArgs.from_namespace(ns)
    robot = args.keys().robot
    opt = CheckOptions(service=ns.service, joint=ns.joint, speed=ns.speed, ttl=ns.ttl,
                       long_ttl=ns.long_ttl, margin=ns.margin, window=ns.window,
                       min_joint_rate=ns.min_joint_rate, stop_tolerance=ns.stop_tolerance,
                       strict_liveliness=ns.strict_liveliness)

    def show(r: CheckResult) -> None:
        if not ns.json:
            print(f"  {r.status}  {r.name}", file=sys.stderr, flush=True)

    results = run_checks(args, robot, opt, only=ns.only, progress=show)
    if ns.json:
        print(json.dumps({"robot": robot, "passed": all(r.passed for r in results),
                          "results": [asdict(r) for r in results]}, indent=2, default=str))
    else:
        print(format_table(results))
    return 0 if results and all(r.passed for r in results) else 1
