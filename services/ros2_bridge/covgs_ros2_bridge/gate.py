"""What the bridge lets through to the ROS velocity controller, and when it sends zeros.

A ROS 2 velocity controller (``forward_command_controller`` and kin) keeps applying the last
array it received, forever. covgs commands instead expire after their ttl. The gate bridges the
two: it forwards each valid command, and sends one array of zeros when the command expires,
when the controller that sent it loses its liveliness token, when an e-stop engages, or when a
joint reaches a limit while moving towards it. Pure logic (time is passed in), so it tests
without a bus.
"""

from __future__ import annotations

import threading

import numpy as np
from covgs_shared.messages import JointCommand
from covgs_shared.safety import LostControllers


class CommandRejected(ValueError):
    pass


class CommandGate:
    def __init__(self, joint_names: list[str], command_joints: list[str],
                 max_velocity: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 ttl_max: float) -> None:
        self.joint_names = list(joint_names)
        self._index = {n: i for i, n in enumerate(self.joint_names)}
        self._out = np.array([self._index[n] for n in command_joints])
        self.max_velocity = np.asarray(max_velocity, dtype=np.float64)
        self.lower = np.asarray(lower, dtype=np.float64)
        self.upper = np.asarray(upper, dtype=np.float64)
        self.ttl_max = ttl_max
        self.positions: np.ndarray | None = None
        self._lock = threading.Lock()
        self._active = False  # True while a non-expired command is being applied
        self._expiry = 0.0
        self._source = ""
        self._sent: np.ndarray | None = None  # last velocities sent, covgs joint order
        self._lost = LostControllers()
        self.estopped = False

    @property
    def active(self) -> bool:
        return self._active

    def _to_ros(self, v: np.ndarray) -> np.ndarray:
        return v[self._out]

    def _guard(self, v: np.ndarray) -> np.ndarray:
        if self.positions is None:
            return v
        out = v.copy()
        out[(self.positions >= self.upper) & (out > 0)] = 0.0
        out[(self.positions <= self.lower) & (out < 0)] = 0.0
        return out

    def _stop(self) -> np.ndarray:
        self._active = False
        self._sent = np.zeros(len(self.joint_names))
        return self._to_ros(self._sent)

    def command(self, cmd: JointCommand, now: float) -> np.ndarray | None:
        """The array to send for ``cmd`` (controller order), or None if it changes nothing."""
        names = cmd.names or self.joint_names
        if len(names) != cmd.velocities.shape[0]:
            raise CommandRejected(f"{cmd.velocities.shape[0]} velocities for {len(names)} joints")
        unknown = [n for n in names if n not in self._index]
        if unknown:
            raise CommandRejected(f"unknown joints {unknown}")
        if not np.all(np.isfinite(cmd.velocities)):
            raise CommandRejected("non-finite velocities")
        with self._lock:
            if self.estopped:
                raise CommandRejected("e-stop engaged")
            if cmd.source in self._lost:
                raise CommandRejected(f"controller {cmd.source} is gone")
            v = np.zeros(len(self.joint_names))
            v[[self._index[n] for n in names]] = cmd.velocities
            v = self._guard(np.clip(v, -self.max_velocity, self.max_velocity))
            # never later than ttl after receipt, even for a command stamped in the future
            start = min(cmd.stamp, now) if cmd.stamp > 0 else now
            expiry = start + min(cmd.ttl, self.ttl_max)
            if expiry <= now:
                raise CommandRejected("expired on arrival")
            self._active = True
            self._expiry = expiry
            self._source = cmd.source
            self._sent = v
            return self._to_ros(v)

    def tick(self, now: float) -> np.ndarray | None:
        """Call often: zeros once on expiry; a re-guarded array when a joint hits a limit."""
        with self._lock:
            if not self._active:
                return None
            if now >= self._expiry:
                return self._stop()
            assert self._sent is not None
            guarded = self._guard(self._sent)
            if not np.array_equal(guarded, self._sent):
                self._sent = guarded
                return self._to_ros(guarded)
            return None

    def controller_lost(self, instance: str) -> np.ndarray | None:
        """Zeros if ``instance`` was in command; its later commands are rejected from now on.

        Zenoh does not order a token's deletion after the last data its session sent: on busy
        cores the controller's last command often arrives after the deletion. Were it applied,
        the arm would move on for a whole ttl after the controller died.
        """
        with self._lock:
            if not self._lost.lost(instance):
                return None
            if self._active and instance == self._source:
                return self._stop()
            return None

    def controller_seen(self, instance: str) -> None:
        """The token of ``instance`` is (back) up: its commands count again."""
        self._lost.seen(instance)

    def estop(self, engaged: bool) -> np.ndarray | None:
        with self._lock:
            was = self.estopped
            self.estopped = engaged
            if engaged and not was:
                return self._stop()
            return None

    def shutdown(self) -> np.ndarray | None:
        with self._lock:
            return self._stop() if self._active else None
