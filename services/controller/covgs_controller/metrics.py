"""Trial success from the simulator's ground truth (evaluation only; nothing that acts reads it).

A hammering trial succeeds when the striking face's centre is within the face's radius of the
nail's top and the head axis is within ``max_angle_deg`` of the nail's axis. The axes are
compared as unoriented lines, as the parallel constraint does; the oriented angle (head axis
``from -> to`` points back-to-face, so striking means it points *against* the nail's
``from -> to``) is reported too, so a hammer that ends up upside down is visible.

Pure: no zenoh.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass

import numpy as np
from covgs_shared.messages import Truth
from covgs_shared.task import ConstraintSpec, TaskError, TaskSpec, load_task


@dataclass(frozen=True)
class HammeringKeys:
    """The Truth names the judge reads: the point-to-point constraint's tool point (the face)
    and target point, the parallel constraint's tool line and target line."""

    face: str
    target: str
    tool_axis: str
    target_axis: str

    @classmethod
    def from_task(cls, task: TaskSpec) -> HammeringKeys:
        """The names from the task file, so that they live there only. Raises TaskError for a
        task without exactly one point-to-point and one parallel constraint."""
        def one(form: str) -> ConstraintSpec:
            found = [c for c in task.constraints if c.form == form]
            if len(found) != 1:
                raise TaskError(f"the hammering judge needs one {form} constraint; task "
                                f"{task.name!r} has {len(found)}")
            return found[0]

        pp, ll = one("point_to_point"), one("parallel")
        return cls(face=pp.tool, target=pp.target, tool_axis=ll.tool, target_axis=ll.target)


@dataclass(frozen=True)
class TrialErrors:
    distance_m: float  # |face centre - nail top|
    radius_m: float  # the face's radius: the distance that counts as on target
    angle_deg: float  # unoriented angle between the head axis and the nail axis, [0, 90]
    strike_angle_deg: float  # angle between the head axis and the downward nail axis, [0, 180]

    def success(self, max_angle_deg: float = 10.0) -> bool:
        return self.distance_m <= self.radius_m and self.angle_deg <= max_angle_deg

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def _axis(truth: Truth, name: str) -> np.ndarray:
    d = np.asarray(truth.points_world[f"{name}.to"]) - np.asarray(truth.points_world[f"{name}.from"])
    return d / max(float(np.linalg.norm(d)), 1e-12)


@functools.cache
def _hammering() -> HammeringKeys:
    return HammeringKeys.from_task(load_task("hammering"))


def trial_errors(truth: Truth, keys: HammeringKeys | None = None,
                 radius_m: float | None = None) -> TrialErrors:
    """3-D errors of one Truth frame; ``keys`` default to the hammering task file's names,
    ``radius_m`` to ``truth.radii[face]``."""
    k = keys or _hammering()
    face = np.asarray(truth.points_world[k.face], dtype=np.float64)
    top = np.asarray(truth.points_world[k.target], dtype=np.float64)
    r = radius_m if radius_m is not None else float(truth.radii.get(k.face, math.nan))
    a = _axis(truth, k.tool_axis)
    b = _axis(truth, k.target_axis)
    c = float(np.clip(a @ b, -1.0, 1.0))
    return TrialErrors(
        distance_m=float(np.linalg.norm(face - top)),
        radius_m=r,
        angle_deg=math.degrees(math.acos(min(abs(c), 1.0))),
        strike_angle_deg=math.degrees(math.acos(-c)),
    )
