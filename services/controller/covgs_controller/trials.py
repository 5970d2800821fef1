"""``covgs eval trials``: hammering trials with random grasps, through the real services.

One private deployment per run (unless ``--connect`` names one): a router, the simulator in
lockstep (``covgs sim --clock lockstep``), the error source (the oracle, or learned
perception with ``--errors perception --model M``) and, for every trial, a fresh controller
process: ``covgs controller`` (``--method uvs``, the default) or a baseline that replaces it
(``--method replay|bc``: ``covgs baseline replay|bc``, flags from ``--method-arg``; these read
no errors, so no error source runs). A trial:

0. (once, with an error source) reset until the source answers a frame: a subscriber's token
   can be visible before the publishers route to it, and a lockstep frame is sent only once;
1. (with an error source) wait until the source has answered the newest frame, so that the
   last trial's last error cannot reach the new controller; start the controller process and
   wait for its token ``covgs/alive/controller/<id>``;
2. ``sim/reset`` with ``{"seed", "hammer"}``: a new random grasp; the reply is the first Truth;
3. watch ``sim/truth``, ``controller/state``, the errors and the commands until the controller
   reports CONVERGED, SETTLED or FAULT, or ``--max-sim-time`` (60 s) of simulated time has
   passed (a wall-clock bound backs this up); stop the controller. Whenever no command follows the
   newest frame within ``--kick-after`` (1 s) of it (with an error source: of its error, which
   is waited for up to ``--error-wait``), publish one zero command, which is how a lockstep sim
   is asked for its next frame.

The trial succeeds when, at the frame where it ended, the striking face's centre is within the
face's radius (``truth.radii['hammer.face_center']``, from ``hammer.yaml``) of the nail's top
and the head axis is within ``--max-angle`` (10) degrees of the nail's axis
(:mod:`covgs_controller.metrics`).

Output (``--json OUT``)::

    {"config": {...}, "results": [{"method", "hammer", "cameras", "trials", "success_rate",
      "successes", "reached", "steps_to_converge": {median, mean, max}, "final_distance_mm": {...},
      "final_angle_deg": {...}, "selection_right": {kind: share}, "details": [{"trial", "seed",
      "success", "phase", "steps", "sim_time", "wall_time", "distance_m", "radius_m",
      "angle_deg", "strike_angle_deg", "first_success_step", "success_frames", "detail", "kicks",
      "error_norms", "phases", "selection_right", "selection_series", "truth_series",
      "explorations"}, ...]},
      ...]}

``error_norms[k]`` / ``phases[k]``: the controller's ``ControllerState.error_norm`` (the
normalised error's norm; a baseline reports its own measure) and phase for the frame ``k``
steps after the reset (``error_seq = f0 + k``), from the first state published for it; None
where the controller published none (or a NaN norm). ``selection_right``: with an error
source, per constraint kind the share of the trial's error frames whose selected features were
right in every camera, judged against the truth of the same frame
(:func:`covgs_shared.judge.correct`, the test of the selection evaluation); a hammer's record
holds the mean over its trials. ``selection_series[kind]``: per step as ``error_norms``,
``right`` (1/0), ``tool_right`` and ``target_right`` (each part's own test, 1/0: which side
of a constraint went wrong), ``error`` (that constraint's error norm over the cameras, in its
own units: pixels, sines), ``score`` (the least top-1 selection score over the cameras) and
each part's miss, the larger over the cameras: ``tool_angle_deg`` / ``target_angle_deg`` for
a line part (its image angle to its truth axis), ``tool_offset_px`` / ``target_offset_px`` for
a point part (its pixel distance to its truth point); absent where no frame had the part in
every view. A line a few degrees off, or a point on the face but off its centre, passes the
test of ``right``.
``truth_series``: per step as ``error_norms``, the judge's ``distance_mm`` and ``angle_deg``.
``explorations``: ``[{"step", "why"}]``, each exploration's first step and the controller's
reason (``initial Jacobian``, ``re-probe: error grew to ...``, ``re-probe: stalled at ...``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh
from covgs_shared.bus import SessionArgs, add_session_args, alive, open_session
from covgs_shared.judge import correct_parts, part_misses
from covgs_shared.messages import KIND_ABBREV, ControllerState, GeometricError, JointCommand, Truth
from covgs_shared.procs import PARENT_PID_ENV, free_port, signal_group
from covgs_shared.task import ConstraintSpec, load_task
from covgs_shared.wire import WireError, decode_as

from covgs_controller.metrics import TrialErrors, trial_errors
from covgs_controller.oracle import check_mixed_kinds

FINAL_PHASES = ("CONVERGED", "SETTLED", "FAULT")
KICK_SOURCE = "trials"  # JointCommand.source of the runner's own zero commands


# ---------------------------------------------------------------------------- error sources


@dataclass(frozen=True)
class ErrorSource:
    """How to start an error source and which token says it is up."""

    name: str  # the controller's --errors value
    service: str  # its liveliness service name
    argv: Callable[[argparse.Namespace], list[str]]
    method: Callable[[argparse.Namespace], str]


def _oracle_argv(ns: argparse.Namespace) -> list[str]:
    return [sys.executable, "-u", "-m", "covgs_controller.oracle", *ns.source_arg]


def _perception_argv(ns: argparse.Namespace) -> list[str]:
    if not ns.model:
        raise SystemExit("--errors perception needs --model M")
    # the frame set's cameras, given: a lockstep sim sends no images to learn them from until
    # it is commanded, and the controller waits for the first error to command
    cams = ["--cameras", ",".join(ns.camera_names)] if getattr(ns, "camera_names", None) else []
    return [sys.executable, "-u", "-m", "covgs_perception", "--model", ns.model, *cams,
            "--no-follow-jobs", *ns.source_arg]


#: adding an error source is one entry here (and a key + token in the controller)
SOURCES = {
    "oracle": ErrorSource("oracle", "oracle", _oracle_argv, lambda ns: "uvs+oracle"),
    "perception": ErrorSource("perception", "perception", _perception_argv,
                              lambda ns: f"covgs-il+uvs:{Path(ns.model).stem if ns.model else '?'}"),
}



# ---------------------------------------------------------------------------- methods


@dataclass(frozen=True)
class Method:
    """The per-trial controller process: the UVS controller or a baseline replacing it."""

    name: str  # the --method value
    command: tuple[str, ...]  # covgs sub-command
    label: Callable[[argparse.Namespace], str]
    needs_errors: bool  # runs on an error source (else none is started)


#: a baseline is a drop-in for the controller process: same token, same ControllerState stream
METHODS = {
    "uvs": Method("uvs", ("controller",), lambda ns: SOURCES[ns.errors].method(ns), True),
    "replay": Method("replay", ("baseline", "replay"), lambda ns: "trajectory-replay", False),
    "bc": Method("bc", ("baseline", "bc"), lambda ns: "behaviour-cloning", False),
}


def trial_budget(ns: argparse.Namespace) -> float:
    """The controller's ``--budget`` (s): ``--budget``, or by default ``--budget-margin`` less
    than ``--max-sim-time`` (the return to the best iterate takes a few frames); 0: none."""
    if ns.budget is None:
        return max(float(ns.max_sim_time) - float(ns.budget_margin), 0.0)
    return float(ns.budget)


def served_errors(ns: argparse.Namespace) -> str:
    """The error stream the controller servos on: the source's, or with ``--truth-for`` the
    oracle's, which mixes the truth into perception's errors (an ablation)."""
    return "oracle" if getattr(ns, "truth_for", None) else ns.errors


def truth_for_kinds(ns: argparse.Namespace) -> list[str]:
    return [k.strip() for k in (getattr(ns, "truth_for", None) or "").split(",") if k.strip()]


def _mixing_oracle_argv(ns: argparse.Namespace) -> list[str]:
    """The oracle that answers perception's errors with ``--truth-for``'s blocks from the
    truth: it keeps the learned blocks of the task's other kinds."""
    truth = set(truth_for_kinds(ns))
    learned = [c.kind for c in load_task("hammering").constraints if c.kind not in truth]
    return [sys.executable, "-u", "-m", "covgs_controller.oracle", "--learned", ",".join(learned)]


def controller_argv(ns: argparse.Namespace, hammer: str, instance: str, session: list[str]) -> list[str]:
    """The per-trial controller process; ``{hammer}`` in ``--method-arg`` is the trial's hammer."""
    m = METHODS[ns.method]
    extra = [a.replace("{hammer}", hammer) for a in ns.method_arg]
    if m.name == "uvs":
        # the trial's time limit is the controller's budget (a --controller-arg=--budget after
        # it wins): it ends the trial at its best iterate, not wherever the limit finds the arm
        budget = trial_budget(ns)
        return _covgs(*m.command, "--errors", served_errors(ns), "--instance", instance,
                      *([f"--budget={budget:g}"] if budget > 0 else []),
                      *ns.controller_arg, *extra, *session)
    return _covgs(*m.command, "--instance", instance, *extra, *session)


# ---------------------------------------------------------------------------- processes


class Services:
    """Child processes in their own process groups, logs in one folder, always cleaned up."""

    def __init__(self, log_dir: Path, env: dict[str, str]) -> None:
        self.log_dir = log_dir
        self.env = env
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = (self.log_dir / f"{name}.log").open("ab")
        log.write(f"$ {shlex.join(argv)}\n".encode())
        log.flush()
        p = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True,
                             env={**self.env, PARENT_PID_ENV: str(os.getpid())})
        self.procs[name] = p
        return p

    def stop(self, name: str, grace: float = 5.0) -> None:
        p = self.procs.pop(name, None)
        if p is None or p.poll() is not None:
            return
        signal_group(p.pid, signal.SIGINT)
        try:
            p.wait(grace)
        except subprocess.TimeoutExpired:
            signal_group(p.pid, signal.SIGKILL)
            p.wait()

    def check(self, name: str) -> None:
        p = self.procs.get(name)
        if p is not None and p.poll() is not None:
            tail = self.tail(name).replace("\n", "\n    ")
            raise RuntimeError(f"{name} exited with code {p.returncode}; see {self.log_dir / name}.log:"
                               f"\n    {tail}")

    def tail(self, name: str, lines: int = 20) -> str:
        f = self.log_dir / f"{name}.log"
        return "\n".join(f.read_text(errors="replace").splitlines()[-lines:]) if f.exists() else ""

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)


def _covgs(*args: str) -> list[str]:
    return [sys.executable, "-u", "-m", "covgs_shared.cli", *args]


def resolve_cameras(value: str) -> str:
    """``stereo`` / ``mono`` (the sim's shipped files) or a path."""
    p = Path(value)
    if p.suffix in (".yaml", ".yml"):
        return str(p.resolve())
    from covgs_sim.cameras import CAMERAS_DIR

    f = Path(CAMERAS_DIR) / f"{value}.yaml"
    if not f.exists():
        raise SystemExit(f"no camera file {value!r} (looked for {f})")
    return str(f)


# ---------------------------------------------------------------------------- watching


class Watcher:
    """What a trial needs to see: truths by frame, controller states, error frames, commands.

    Arrival times (monotonic) of the newest frame, the newest error and the newest command let
    the trial loop tell a stalled lockstep loop from a slow one.
    """

    def __init__(self, session: zenoh.Session, args: SessionArgs, error_key: str | None) -> None:
        keys = args.keys()
        self.cond = threading.Condition()
        self.truths: dict[int, Truth] = {}  # the newest 128-256 frames
        self.judged: dict[int, TrialErrors] = {}  # frame -> the judge's errors, every frame
        self.latest_truth: Truth | None = None
        self.states: list[ControllerState] = []
        self.last_error_seq = -1
        self.frame_at = math.nan  # arrival of latest_truth
        self.error_at: dict[int, float] = {}  # image_seq -> arrival of its error
        self.command_at = math.nan  # arrival of the newest command (kicks too)
        self.commands = 0  # commands since the count was last zeroed (kicks are counted by the runner)
        # judging each error frame's selection against the truth of its frame (set up once the
        # cameras' intrinsics are known): frame -> {constraint kind: (tool's part right,
        # target's part right) in every camera}; ``right`` is both
        self.specs: dict[str, ConstraintSpec] = {}  # constraint name -> spec; empty: no judging
        self.Ks: dict[str, np.ndarray] = {}
        self.parts: dict[int, dict[str, tuple[bool, bool]]] = {}
        # frame -> {constraint kind: (the error's norm over the cameras, in its own units
        # (pixels, sines), the least top-1 score over the cameras)}
        self.sizes: dict[int, dict[str, tuple[float, float]]] = {}
        # frame -> {constraint kind: {judge.part_misses' key: the larger over the cameras, NaN
        # where a camera's part had no finite pixels}}
        self.misses: dict[int, dict[str, dict[str, float]]] = {}
        self._unjudged: dict[int, GeometricError] = {}
        self._subs = [
            session.declare_subscriber(keys.sim_truth, self._cb(Truth, self._on_truth)),
            session.declare_subscriber(keys.controller_state, self._cb(ControllerState, self._on_state)),
            session.declare_subscriber(keys.cmd_joint_velocity, self._cb(JointCommand, self._on_command)),
        ]
        if error_key is not None:
            self._subs.append(session.declare_subscriber(error_key, self._cb(GeometricError, self._on_error)))

    def _cb(self, cls: Any, fn: Callable[[Any], None]) -> Callable[[zenoh.Sample], None]:
        def inner(sample: zenoh.Sample) -> None:
            try:
                msg = decode_as(cls, sample.payload.to_bytes())
            except WireError:
                return
            with self.cond:
                fn(msg)
                self.cond.notify_all()
        return inner

    def _on_truth(self, t: Truth) -> None:
        self.truths[t.frame_id] = t
        self.judged[t.frame_id] = trial_errors(t)
        e = self._unjudged.pop(t.frame_id, None)
        if e is not None:
            self._judge(e, t)
        if len(self.truths) > 256:
            for k in sorted(self.truths)[:-128]:
                del self.truths[k]
        if self.latest_truth is None or t.frame_id >= self.latest_truth.frame_id:
            self.latest_truth = t
            self.frame_at = time.monotonic()

    def _on_state(self, s: ControllerState) -> None:
        self.states.append(s)

    def _on_error(self, e: GeometricError) -> None:
        self.last_error_seq = max(self.last_error_seq, e.image_seq)
        self.error_at.setdefault(e.image_seq, time.monotonic())
        if len(self.error_at) > 256:
            for k in sorted(self.error_at)[:-128]:
                del self.error_at[k]
        if self.specs and e.image_seq not in self.parts:
            t = self.truths.get(e.image_seq)
            if t is not None:
                self._judge(e, t)
            else:  # the error overtook its frame's truth
                self._unjudged[e.image_seq] = e
                for k in sorted(self._unjudged)[:-64]:
                    del self._unjudged[k]

    @property
    def right(self) -> dict[int, dict[str, bool]]:
        """Frame -> {constraint kind: the whole choice right in every camera}, from ``parts``."""
        return {f: {k: tool and target for k, (tool, target) in p.items()}
                for f, p in self.parts.items()}

    def _judge(self, e: GeometricError, t: Truth) -> None:
        parts: dict[str, tuple[bool, bool]] = {}
        sq: dict[str, float] = {}
        score: dict[str, float] = {}
        misses: dict[str, dict[str, float]] = {}
        for b in e.blocks:
            spec = self.specs.get(b.name)
            if spec is None or b.camera not in self.Ks or b.camera not in t.points_px:
                continue
            tool_ok, target_ok = correct_parts(spec, b.pixels, t, b.camera, self.Ks[b.camera])
            was = parts.get(b.kind, (True, True))
            parts[b.kind] = (was[0] and tool_ok, was[1] and target_ok)
            kind_misses = misses.setdefault(b.kind, {})
            for key, v in part_misses(spec, b.pixels, t, b.camera).items():
                # max() would drop a NaN (a view without its part) for the other view's value
                was_v = kind_misses.get(key, -math.inf)
                kind_misses[key] = math.nan if math.isnan(was_v) or math.isnan(v) else max(was_v, v)
            sq[b.kind] = sq.get(b.kind, 0.0) + float(np.sum(np.square(b.error)))
            top = float(b.scores[0]) if b.scores.size else math.nan
            score[b.kind] = min(score.get(b.kind, math.inf), top)
        self.parts[e.image_seq] = parts
        self.sizes[e.image_seq] = {k: (math.sqrt(v), score[k]) for k, v in sq.items()}
        self.misses[e.image_seq] = misses
        if len(self.parts) > 4096:
            for k in sorted(self.parts)[:-2048]:
                del self.parts[k]
                self.sizes.pop(k, None)
                self.misses.pop(k, None)

    def _on_command(self, c: JointCommand) -> None:
        if c.source != KICK_SOURCE:
            self.commands += 1
            self.command_at = time.monotonic()

    def wait(self, pred: Callable[[], Any], timeout: float) -> Any:
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                v = pred()
                left = deadline - time.monotonic()
                if v or left <= 0:
                    return v
                self.cond.wait(min(left, 0.5))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def step_series(states: list[ControllerState], f0: int,
                last: int) -> tuple[list[float | None], list[str | None]]:
    """(error norm, phase) per frame ``f0..last`` from the first state published for each."""
    n = max(0, last - f0 + 1)
    norms: list[float | None] = [None] * n
    phases: list[str | None] = [None] * n
    for s in states:
        k = s.error_seq - f0
        if 0 <= k < n:
            if phases[k] is None:
                phases[k] = s.phase
            if norms[k] is None and math.isfinite(s.error_norm):
                norms[k] = float(s.error_norm)
    return norms, phases


def last_in_time(truths: dict[int, Truth], t0: Truth, max_sim_time: float) -> Truth | None:
    """The newest frame of the trial that began with ``t0`` whose simulated time is within
    ``max_sim_time``. A trial stopped by the limit is judged there: the frame after it, which
    the command in flight when the limit was reached has already made, is over the limit."""
    inside = [t for t in truths.values()
              if t.frame_id >= t0.frame_id and t.stamp - t0.stamp <= max_sim_time + 1e-6]
    return max(inside, key=lambda t: t.frame_id) if inside else None


def truth_series(judged: dict[int, TrialErrors], f0: int, last: int
                 ) -> dict[str, list[float | None]]:
    """The judge's errors per frame ``f0..last``: ``distance_mm`` (face centre to nail top) and
    ``angle_deg`` (head axis to nail axis), None where no Truth of the frame arrived. They show
    where a trial was when its error did what it did (an arm that reached the nail and left)."""
    n = max(0, last - f0 + 1)
    out: dict[str, list[float | None]] = {"distance_mm": [None] * n, "angle_deg": [None] * n}
    for i in range(n):
        err = judged.get(f0 + i)
        if err is not None:
            out["distance_mm"][i] = 1e3 * err.distance_m
            out["angle_deg"][i] = err.angle_deg
    return out


def exploration_starts(states: list[ControllerState], f0: int, last: int
                       ) -> list[dict[str, Any]]:
    """Each exploration that began on a frame ``f0..last``: ``{"step": k, "why": detail}``, k
    steps after the reset, ``detail`` the controller's reason ("initial Jacobian", "re-probe:
    stalled at ...", ...), from the states in the order they were published."""
    out: list[dict[str, Any]] = []
    before: str | None = None
    for s in states:
        if s.phase == "EXPLORE" and before != "EXPLORE" and f0 <= s.error_seq <= last:
            out.append({"step": s.error_seq - f0, "why": s.detail})
        before = s.phase
    return out


def selection_series(right: dict[int, dict[str, bool]], sizes: dict[int, dict[str, tuple[float, float]]],
                     f0: int, last: int, parts: dict[int, dict[str, tuple[bool, bool]]] | None = None,
                     misses: dict[int, dict[str, dict[str, float]]] | None = None
                     ) -> dict[str, dict[str, list[float | None]]]:
    """Per constraint kind, ``{"right", "tool_right", "target_right", "error", "score"}`` per
    frame ``f0..last`` (None where the frame's selection was not judged), and the parts'
    misses (``tool_angle_deg``, ``target_offset_px``...: :func:`covgs_shared.judge.part_misses`,
    a series where some frame had it in every camera); see :class:`TrialResult`. ``parts``,
    ``misses``: the Watcher's per-part judgement and misses (None: no such series)."""
    n = max(0, last - f0 + 1)
    kinds = sorted({k for f in range(f0, last + 1) for k in right.get(f, {})})
    out: dict[str, dict[str, list[float | None]]] = {
        k: {"right": [None] * n, "error": [None] * n, "score": [None] * n} for k in kinds}
    if parts is not None:
        for k in kinds:
            out[k]["tool_right"], out[k]["target_right"] = [None] * n, [None] * n
    for i in range(n):
        for k, ok in right.get(f0 + i, {}).items():
            out[k]["right"][i] = float(ok)
            part = None if parts is None else parts.get(f0 + i, {}).get(k)
            if part is not None:
                out[k]["tool_right"][i], out[k]["target_right"][i] = float(part[0]), float(part[1])
            for key, v in ({} if misses is None else misses.get(f0 + i, {}).get(k, {})).items():
                if not math.isnan(v):  # NaN: a view without its part
                    out[k].setdefault(key, [None] * n)[i] = v
            size = sizes.get(f0 + i, {}).get(k)
            if size is not None:
                out[k]["error"][i] = size[0] if math.isfinite(size[0]) else None
                out[k]["score"][i] = size[1] if math.isfinite(size[1]) else None
    return out


# ---------------------------------------------------------------------------- trials


@dataclass
class TrialResult:
    trial: int
    seed: int
    success: bool
    phase: str
    steps: int
    sim_time: float
    wall_time: float
    distance_m: float
    radius_m: float
    angle_deg: float
    strike_angle_deg: float
    first_success_step: int | None
    # frames of the trial that met the success test: a trial that reached the nail and left
    # it has some, one that never got there none
    success_frames: int = 0
    detail: str = ""
    kicks: int = 0  # zero commands the runner sent to a stalled lockstep loop
    error_norms: list[float | None] = field(default_factory=list)  # per step, see the module doc
    phases: list[str | None] = field(default_factory=list)
    # per constraint kind, the share of the trial's error frames whose selection was right in
    # every camera (covgs_shared.judge); empty without an error source
    selection_right: dict[str, float] = field(default_factory=dict)
    # per constraint kind, per step as error_norms: {"right", "tool_right", "target_right": 1/0,
    # "error": the error's norm in its own units (pixels, sines), "score": the top-1 selection
    # score, the parts' misses "tool_angle_deg", "target_offset_px"...} (None: not judged)
    selection_series: dict[str, dict[str, list[float | None]]] = field(default_factory=dict)
    # per step as error_norms: the judge's distance_mm and angle_deg (truth_series)
    truth_series: dict[str, list[float | None]] = field(default_factory=dict)
    # each exploration's first step and the controller's reason (exploration_starts)
    explorations: list[dict[str, Any]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "mean": None, "max": None}
    a = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(a)), "mean": float(np.mean(a)), "max": float(np.max(a))}


class TrialRunner:
    def __init__(self, ns: argparse.Namespace, args: SessionArgs, services: Services) -> None:
        self.ns = ns
        self.args = args
        self.keys = args.keys()
        self.services = services
        self.method = METHODS[ns.method]
        self.session = open_session(args)
        error_key: str | None = None
        if self.method.needs_errors:
            error_key = (self.keys.oracle_error if served_errors(ns) == "oracle"
                         else self.keys.perception_error)
        self.watch = Watcher(self.session, args, error_key)
        self.kick_pub = self.session.declare_publisher(self.keys.cmd_joint_velocity)
        self.joint_names: list[str] = []
        self._kicks = 0  # this trial's
        self._reset_at = math.nan

    def close(self) -> None:
        self.watch.close()
        self.kick_pub.undeclare()
        self.session.close()

    def _wait_alive(self, service: str, timeout: float, proc: str | None = None,
                    instance: str | None = None) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc:
                self.services.check(proc)
            live = alive(self.session, self.keys, service, timeout=0.5)
            if live and (instance is None or (service, instance) in live):
                return
            self.watch.wait(lambda: False, 0.1)
        raise RuntimeError(f"{service} did not come up in {timeout:.0f} s")

    def reset(self, seed: int, hammer: str) -> Truth:
        payload = msgpack.packb({"seed": seed, "hammer": hammer}, use_bin_type=True)
        for _ in range(3):
            for reply in self.session.get(self.keys.sim_reset, payload=payload, timeout=30.0):
                if reply.ok is not None:
                    return decode_as(Truth, reply.ok.payload.to_bytes())
                why = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "?"
                raise RuntimeError(f"sim reset failed: {why}")
        raise RuntimeError("the simulator did not answer sim/reset")

    def kick(self) -> None:
        """One zero command: a lockstep sim answers it with its next frame."""
        n = len(self.joint_names) or 7
        cmd = JointCommand(velocities=np.zeros(n), ttl=0.1, names=list(self.joint_names),
                           source=KICK_SOURCE, stamp=time.time())
        self.kick_pub.put(cmd.encode())

    def _stalled(self, f0: int) -> bool:
        """Called with the watcher's lock held: is the lockstep loop waiting for a command that
        will not come?

        Each command (the controller's or a kick) makes one frame after the reset frame ``f0``.
        When the sim owes no frame, the newest one is waiting for its command; none is coming
        when there is no error source, or the error of that frame arrived ``--kick-after`` ago,
        or none came within ``--error-wait`` (a frame the source skipped). When the sim owes a
        frame and nothing happened for 10 s, a command was lost on the way (or two arrived
        within one step): ask again."""
        w, ns, now = self.watch, self.ns, time.monotonic()
        t = w.latest_truth
        newest = t.frame_id if t is not None and t.frame_id >= f0 else f0
        frame_at = w.frame_at if t is not None and t.frame_id >= f0 else self._reset_at
        if w.commands + self._kicks > newest - f0:
            last = max(frame_at, w.command_at if math.isfinite(w.command_at) else frame_at)
            return now - last > max(10.0, 10 * ns.kick_after)
        ref = frame_at
        if self.method.needs_errors:
            err_at = w.error_at.get(newest)
            if err_at is None:
                return now - frame_at > ns.error_wait
            ref = max(ref, err_at)
        return now - ref > ns.kick_after

    def warm_up(self, seed: int, hammer: str, timeout: float = 120.0) -> None:
        """Before the first trial: reset until the error source answers a frame (no controller
        runs yet, so nothing moves). A subscriber's token can be visible before the publishers
        route to it, and a lockstep sim sends each frame once: the first frame after the source
        came up may never reach it."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            f = self.reset(seed, hammer).frame_id

            def answered(f: int = f) -> bool:
                return self.watch.last_error_seq >= f

            if self.watch.wait(answered, 3.0):
                return
            self.check_sources()
        raise RuntimeError(f"the error source answered no frame in {timeout:.0f} s")

    def check_sources(self) -> None:
        """Raises if an error source's process has exited."""
        self.services.check(self.ns.errors)
        if truth_for_kinds(self.ns):
            self.services.check("oracle")

    def drain(self) -> bool:
        """Before a trial's controller starts: wait (up to ``--error-wait``) until the error
        source has answered the newest frame. The last trial's last error may still be on its
        way (a slow source on a loaded machine); the new controller would take it for its
        first frame and command a probe, which the lockstep sim, reset meanwhile, turns into a
        step of the new episode: the trial is then not the one its seed names. -> drained."""
        if not self.method.needs_errors:
            return True

        def answered() -> bool:
            t = self.watch.latest_truth
            return t is None or self.watch.last_error_seq >= t.frame_id

        return bool(self.watch.wait(answered, self.ns.error_wait))

    def run_trial(self, hammer: str, trial: int, seed: int) -> TrialResult:
        ns = self.ns
        name = f"ctl-{hammer}-{trial}-{uuid.uuid4().hex[:4]}"
        self.drain()
        self.services.start("controller", controller_argv(ns, hammer, name, self.args.to_argv()))
        wall0 = time.monotonic()
        self._kicks = 0
        try:
            self._wait_alive("controller", 60.0, proc="controller", instance=name)
            with self.watch.cond:
                self.watch.states.clear()
                self.watch.commands = 0
            t0 = self.reset(seed, hammer)
            f0 = t0.frame_id
            self._reset_at = time.monotonic()
            first_ok: int | None = None
            final: ControllerState | None = None
            wall_limit = wall0 + ns.max_wall

            def done() -> bool:
                nonlocal final
                for s in self.watch.states:
                    if s.phase in FINAL_PHASES and s.error_seq >= f0:
                        final = s
                        return True
                t = self.watch.latest_truth
                return bool(t is not None and t.frame_id >= f0 and t.stamp - t0.stamp >= ns.max_sim_time)

            while time.monotonic() < wall_limit:
                if self.watch.wait(lambda: done() or self._stalled(f0), 1.0):
                    if done():
                        break
                    with self.watch.cond:
                        self._kicks += 1
                        self.watch.command_at = time.monotonic()
                    self.kick()
                self.services.check("controller")
                if self.method.needs_errors:
                    self.check_sources()
            with self.watch.cond:
                if final is not None and final.error_seq in self.watch.truths:
                    end = self.watch.truths[final.error_seq]
                else:  # the time limit (or the wall clock): the last frame within the limit
                    end = last_in_time(self.watch.truths, t0, ns.max_sim_time) \
                        or self.watch.latest_truth or t0
                # the first frame of the trial that met the success criterion (the watcher
                # judged every frame as it came)
                met = [k - f0 for k in sorted(self.watch.judged) if f0 <= k <= end.frame_id
                       and self.watch.judged[k].success(ns.max_angle)]
                first_ok = met[0] if met else None
                phase = final.phase if final is not None else (
                    self.watch.states[-1].phase if self.watch.states else "?")
                detail = final.detail if final is not None else (
                    "timeout" if time.monotonic() >= wall_limit else "sim time limit")
                norms, phases = step_series(self.watch.states, f0, end.frame_id)
                explorations = exploration_starts(self.watch.states, f0, end.frame_id)
                right = self.watch.right
                judged = [r for k, r in right.items() if f0 <= k <= end.frame_id]
                kinds = sorted({kind for r in judged for kind in r})
                selection_right = {kind: float(np.mean([r[kind] for r in judged if kind in r]))
                                   for kind in kinds}
                series = selection_series(right, self.watch.sizes, f0, end.frame_id,
                                          self.watch.parts, self.watch.misses)
                judged_series = truth_series(self.watch.judged, f0, end.frame_id)
        finally:
            self.services.stop("controller")
        err = trial_errors(end)
        in_time = end.stamp - t0.stamp <= ns.max_sim_time + 1e-6
        return TrialResult(
            trial=trial, seed=seed, success=err.success(ns.max_angle) and in_time,
            phase=phase, steps=end.frame_id - f0, sim_time=end.stamp - t0.stamp,
            wall_time=time.monotonic() - wall0, distance_m=err.distance_m, radius_m=err.radius_m,
            angle_deg=err.angle_deg, strike_angle_deg=err.strike_angle_deg,
            first_success_step=first_ok, success_frames=len(met), detail=detail,
            kicks=self._kicks, error_norms=norms, phases=phases,
            selection_right=selection_right, selection_series=series,
            truth_series=judged_series, explorations=explorations,
        )


def summarise(method: str, hammer: str, cameras: str, results: list[TrialResult]) -> dict[str, Any]:
    ok = [r for r in results if r.success]
    # within the tolerance, and before a budget was spent (which settles a converged controller
    # where it is, at the budget's step count)
    conv = [float(r.steps) for r in results
            if r.phase == "CONVERGED" and not r.detail.startswith("settled")]
    return {
        "method": method, "hammer": hammer, "cameras": cameras, "trials": len(results),
        "successes": len(ok), "success_rate": len(ok) / len(results) if results else math.nan,
        # trials that met the success test at some frame, whether or not they ended there
        "reached": sum(r.success_frames > 0 for r in results),
        "steps_to_converge": _stats(conv),
        "final_distance_mm": _stats([1e3 * r.distance_m for r in results]),
        "final_angle_deg": _stats([r.angle_deg for r in results]),
        "selection_right": {kind: float(np.mean([r.selection_right[kind] for r in results
                                                 if kind in r.selection_right]))
                            for kind in sorted({k for r in results for k in r.selection_right})},
        "details": [{k: v for k, v in r.__dict__.items() if k != "extra"} for r in results],
    }


def build_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Hammering trials with random grasps.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--method", choices=sorted(METHODS), default="uvs",
                   help="the per-trial controller process: covgs controller (uvs) or a baseline "
                        "replacing it (covgs baseline replay|bc; no error source runs)")
    p.add_argument("--method-arg", action="append", default=[],
                   help="extra flag for the method's process, '{hammer}' filled in (repeat; e.g. "
                        "--method replay --method-arg=--trajectory --method-arg=traj_{hammer}.json)")
    p.add_argument("--errors", choices=sorted(SOURCES), default="oracle",
                   help="the error source of --method uvs")
    p.add_argument("--model", default=None, help="perception model (with --errors perception)")
    p.add_argument("--truth-for", default=None, metavar="KINDS",
                   help="an ablation (with --errors perception): these constraint kinds' "
                        "blocks come from the simulator's truth, the others from perception "
                        "(comma-separated, e.g. line_to_line)")
    p.add_argument("--hammers", default="A,B,C,D")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--cameras", default="stereo", help="stereo | mono | a camera YAML file")
    p.add_argument("--seed", type=int, default=0, help="trial t of hammer h uses seed + 1000 h + t")
    p.add_argument("--period", type=float, default=0.1, help="the lockstep sim's control period (s)")
    p.add_argument("--max-sim-time", type=float, default=60.0, help="simulated seconds per trial")
    p.add_argument("--budget", type=float, default=None,
                   help="the UVS controller's episode budget (s): once spent, it goes back to "
                        "where its smoothed |E| was least and settles (default: --max-sim-time "
                        "less --budget-margin; 0: none, the trial ends at the limit)")
    p.add_argument("--budget-margin", type=float, default=1.0,
                   help="the default budget's margin under --max-sim-time (s)")
    p.add_argument("--max-wall", type=float, default=300.0, help="wall-clock bound per trial (s)")
    p.add_argument("--max-angle", type=float, default=10.0, help="success: head axis within this (deg)")
    p.add_argument("--kick-after", type=float, default=1.0,
                   help="a zero command when no command follows a frame (or its error) this long (s)")
    p.add_argument("--error-wait", type=float, default=10.0,
                   help="how long a frame's error may take before the frame counts as skipped (s)")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--controller-arg", action="append", default=[],
                   help="extra flag for every covgs controller (--method uvs; repeat; e.g. "
                        "--controller-arg=--gain=1.5)")
    p.add_argument("--sim-arg", action="append", default=[], help="extra flag for the simulator")
    p.add_argument("--source-arg", action="append", default=[], help="extra flag for the error source")
    p.add_argument("--log-dir", default=None, help="service logs (default: a temporary folder)")
    add_session_args(p)
    return p


def main(argv: list[str] | None = None, prog: str = "covgs eval trials") -> int:
    parser = build_parser(prog)
    ns = parser.parse_args(sys.argv[1:] if argv is None else argv)
    method = METHODS[ns.method]
    if not method.needs_errors and (ns.controller_arg or ns.source_arg):
        parser.error(f"--method {ns.method} runs no covgs controller and no error source: "
                     "give its flags with --method-arg")
    if ns.budget is not None and ns.budget < 0:
        parser.error(f"--budget must be >= 0, got {ns.budget:g}")
    if ns.budget_margin < 0:
        parser.error(f"--budget-margin must be >= 0, got {ns.budget_margin:g}")
    if method.needs_errors and ns.errors == "perception" and not ns.model:
        parser.error("--errors perception needs --model M")
    if ns.truth_for is not None:
        if ns.method != "uvs" or ns.errors != "perception":
            parser.error("--truth-for mixes the truth into perception's errors: it needs "
                         "--method uvs --errors perception")
        try:
            check_mixed_kinds(load_task("hammering"), truth_for_kinds(ns))
        except ValueError as e:
            parser.error(f"--truth-for: {e}")
    hammers = [h.strip() for h in ns.hammers.split(",") if h.strip()]
    cameras_file = resolve_cameras(ns.cameras)
    cameras_name = Path(cameras_file).stem
    log_dir = Path(ns.log_dir or tempfile.mkdtemp(prefix="covgs-trials-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    args = SessionArgs.from_namespace(ns)
    env = dict(os.environ)
    services = Services(log_dir, env)
    own_router = not args.connect
    if own_router:
        # a private deployment: nothing else on the machine sees or disturbs these trials
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        args = SessionArgs(mode="client", connect=[endpoint], no_multicast_scouting=True,
                           root=args.root or f"trials{uuid.uuid4().hex[:6]}", robot=args.robot)
        services.env["COVGS_ROOT"] = str(args.root)
    source = SOURCES[ns.errors]
    results: list[dict[str, Any]] = []
    runner: TrialRunner | None = None
    t_start = time.monotonic()
    try:
        if own_router:
            services.start("router", _covgs("router", "--listen", args.connect[0],
                                            "--no-multicast-scouting", "--root", str(args.root)))
        services.start("sim", _covgs("sim", "--clock", "lockstep", "--period", str(ns.period),
                                     "--cameras", cameras_file, "--hammer", hammers[0],
                                     "--seed", str(ns.seed),
                                     # frames come from commands only, not from waiting
                                     "--lockstep-timeout", "3600", *ns.sim_arg, *args.to_argv()))
        runner = TrialRunner(ns, args, services)
        runner._wait_alive("sim", 120.0, proc="sim")
        from covgs_shared.messages import RobotDescription

        desc = runner.session.get(runner.keys.describe, timeout=10.0)
        for reply in desc:
            if reply.ok is not None:
                d = decode_as(RobotDescription, reply.ok.payload.to_bytes())
                runner.joint_names = list(d.joint_names)
                ns.camera_names = [c.name for c in d.cameras]
                with runner.watch.cond:
                    runner.watch.Ks = {c.name: np.asarray(c.K, np.float64) for c in d.cameras}
                    runner.watch.specs = {c.name: c for c in load_task("hammering").constraints}
        if method.needs_errors:
            services.start(source.name, [*source.argv(ns), *args.to_argv()])
            runner._wait_alive(source.service, 120.0, proc=source.name)
            if truth_for_kinds(ns):
                services.start("oracle", [*_mixing_oracle_argv(ns), *args.to_argv()])
                runner._wait_alive("oracle", 120.0, proc="oracle")
            runner.warm_up(ns.seed, hammers[0])
        label = method.label(ns)
        if truth_for_kinds(ns):
            label += f"+truth:{','.join(truth_for_kinds(ns))}"
        print(f"{prog}: {label}, cameras {cameras_name}, hammers {','.join(hammers)}, "
              f"{ns.trials} trials each; logs in {log_dir}", flush=True)
        for hi, hammer in enumerate(hammers):
            trial_results = []
            for t in range(ns.trials):
                seed = ns.seed + 1000 * hi + t
                r = runner.run_trial(hammer, t, seed)
                trial_results.append(r)
                first = "-" if r.first_success_step is None else str(r.first_success_step)
                right = "".join(f" {KIND_ABBREV.get(k, k)} {100 * v:.0f}%"
                                for k, v in r.selection_right.items())
                print(f"  {hammer} #{t:<2} seed {seed:<5} {'OK  ' if r.success else 'FAIL'} "
                      f"{r.phase:<9} steps {r.steps:<4} first-ok {first:<4} "
                      f"ok-frames {r.success_frames:<4} "
                      f"d {1e3 * r.distance_m:6.1f} mm (r {1e3 * r.radius_m:.0f})  "
                      f"angle {r.angle_deg:5.1f} deg  wall {r.wall_time:5.1f} s  {r.detail}"
                      + (f"  selection right:{right}" if right else ""), flush=True)
            summary = summarise(label, hammer, cameras_name, trial_results)
            results.append(summary)
            print(f"{hammer}: success {summary['successes']}/{summary['trials']} "
                  f"({100 * summary['success_rate']:.0f}%), met the test on the way "
                  f"{summary['reached']}/{summary['trials']}, median steps to converge "
                  f"{summary['steps_to_converge']['median']}", flush=True)
    finally:
        if runner is not None:
            runner.close()
        services.stop_all()
    out = {
        "config": {"method": ns.method, "method_label": label,
                   "method_args": ns.method_arg,
                   "errors": ns.errors if method.needs_errors else None,
                   "model": ns.model if method.needs_errors else None,
                   "truth_for": truth_for_kinds(ns), "cameras": cameras_name,
                   "cameras_file": cameras_file, "hammers": hammers, "trials": ns.trials,
                   "seed": ns.seed, "period": ns.period, "max_sim_time": ns.max_sim_time,
                   "max_angle_deg": ns.max_angle, "controller_args": ns.controller_arg,
                   "budget": trial_budget(ns) if ns.method == "uvs" else None,
                   "wall_time": time.monotonic() - t_start, "logs": str(log_dir)},
        "results": results,
    }
    if ns.json:
        Path(ns.json).parent.mkdir(parents=True, exist_ok=True)
        Path(ns.json).write_text(json.dumps(out, indent=2))
    w = max([len("method"), *(len(row["method"]) for row in results)])
    print(f"\n{'method':<{w}} hammer  cameras  success")
    for row in results:
        print(f"{row['method']:<{w}} {row['hammer']:<7} {row['cameras']:<8} "
              f"{row['successes']}/{row['trials']}")
    return 0
