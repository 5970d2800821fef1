"""Every key expression on the covgs bus, in one place.

Default layout (root ``covgs``, configurable with ``COVGS_ROOT`` or ``--root``)::

    covgs/<robot>/camera/<cam>/image        Image          sim / camera bridge  -> perception
    covgs/<robot>/camera/<cam>/overlay      Image          perception (for people to watch)
    covgs/<robot>/joint_state               JointState     sim / robot bridge   -> controller
    covgs/<robot>/cmd/joint_velocity        JointCommand   controller           -> sim / bridge
    covgs/<robot>/cmd/estop                 EmergencyStop  anyone               -> controller, sim
    covgs/<robot>/perception/error          GeometricError perception           -> controller
    covgs/<robot>/oracle/error              GeometricError oracle (from truth)  -> controller
    covgs/<robot>/controller/state          ControllerState controller
    covgs/<robot>/sim/truth                 Truth          sim -> evaluation only
    covgs/<robot>/describe                  RobotDescription (queryable)
    covgs/<robot>/sim/reset                 queryable of the sim only: new trial (see covgs_sim)
    covgs/trainer/jobs/<id>/status          JobStatus      trainer
    covgs/trainer/jobs                      queryable: the current job list
    covgs/alive/<service>/<instance>        liveliness token of each running service
    covgs/status/<service>/<instance>       Status         every service, about once a second
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

DEFAULT_ROOT = "covgs"
DEFAULT_ROBOT = "sim"
#: where the services meet in the default deployment: Zenoh's usual port on loopback.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]+$")


def check_chunk(value: str, what: str) -> str:
    """A key chunk must be a plain name: no ``/``, wildcards or ``$``."""
    if not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} must match [A-Za-z0-9_.-]+")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions for one deployment root and one robot."""

    root: str = DEFAULT_ROOT
    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        for part in self.root.split("/"):
            check_chunk(part, "root")
        check_chunk(self.robot, "robot")

    @classmethod
    def from_env(cls, robot: str | None = None, root: str | None = None) -> Keys:
        return cls(
            root=root or os.environ.get("COVGS_ROOT", DEFAULT_ROOT),
            robot=robot or os.environ.get("COVGS_ROBOT", DEFAULT_ROBOT),
        )

    @property
    def _r(self) -> str:
        return f"{self.root}/{self.robot}"

    def image(self, camera: str) -> str:
        return f"{self._r}/camera/{check_chunk(camera, 'camera')}/image"

    def images(self) -> str:
        return f"{self._r}/camera/*/image"

    def overlay(self, camera: str) -> str:
        return f"{self._r}/camera/{check_chunk(camera, 'camera')}/overlay"

    @staticmethod
    def camera_of(image_key: str) -> str:
        """The camera name in a key of :meth:`image` or :meth:`overlay`."""
        parts = str(image_key).split("/")
        return parts[parts.index("camera") + 1]

    @property
    def joint_state(self) -> str:
        return f"{self._r}/joint_state"

    @property
    def cmd_joint_velocity(self) -> str:
        return f"{self._r}/cmd/joint_velocity"

    @property
    def estop(self) -> str:
        return f"{self._r}/cmd/estop"

    @property
    def perception_error(self) -> str:
        return f"{self._r}/perception/error"

    @property
    def oracle_error(self) -> str:
        return f"{self._r}/oracle/error"

    @property
    def controller_state(self) -> str:
        return f"{self._r}/controller/state"

    @property
    def sim_truth(self) -> str:
        return f"{self._r}/sim/truth"

    @property
    def sim_reset(self) -> str:
        return f"{self._r}/sim/reset"

    @property
    def describe(self) -> str:
        return f"{self._r}/describe"

    def job_status(self, job_id: str) -> str:
        return f"{self.root}/trainer/jobs/{check_chunk(job_id, 'job id')}/status"

    def job_statuses(self) -> str:
        return f"{self.root}/trainer/jobs/*/status"

    @property
    def jobs(self) -> str:
        return f"{self.root}/trainer/jobs"

    def alive(self, service: str, instance: str) -> str:
        return f"{self.root}/alive/{check_chunk(service, 'service')}/{check_chunk(instance, 'instance')}"

    def alive_all(self, service: str | None = None) -> str:
        return f"{self.root}/alive/{service}/*" if service else f"{self.root}/alive/**"

    def status(self, service: str, instance: str) -> str:
        return f"{self.root}/status/{check_chunk(service, 'service')}/{check_chunk(instance, 'instance')}"

    def status_all(self) -> str:
        return f"{self.root}/status/**"

    def parse_alive(self, key: str) -> tuple[str, str]:
        """``covgs/alive/<service>/<instance>`` -> (service, instance)."""
        prefix = f"{self.root}/alive/"
        key = str(key)
        if not key.startswith(prefix):
            raise ValueError(f"{key!r} is not a liveliness key under {prefix}")
        service, _, instance = key[len(prefix) :].partition("/")
        return service, instance
