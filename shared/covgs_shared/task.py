"""Task files: which geometric constraints define a task.

A task file is YAML mapping a task name to a list of constraints::

    hammering: [point_to_point(hammer.face_center, nail.top), parallel(hammer.head_axis, nail.axis)]

Constraint forms (tool feature first, target feature second):

==============================  ===============  =======================  ==========
form                            kind             features                 error dim
==============================  ===============  =======================  ==========
point_to_point(tool.p, tgt.p)   point_to_point   point, point             2 (pixels)
point_to_line(tool.p, tgt.l)    point_to_line    point, line              1 (pixels)
parallel(tool.l, tgt.l)         line_to_line     line, line               1 (sine)
collinear(tool.l, tgt.l)        line_to_line     line, line               2 (pixels)
==============================  ===============  =======================  ==========

A point feature ``obj.name`` is a keypoint; a line feature ``obj.name`` has the keypoints
``obj.name.from`` and ``obj.name.to`` (the naming of :class:`covgs_shared.messages.Truth`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from covgs_shared import geometry
from covgs_shared.messages import ConstraintBlock, Truth

FORMS = {
    "point_to_point": ("point_to_point", "point_to_point", 2),
    "point_to_line": ("point_to_line", "point_to_line", 1),
    "parallel": ("line_to_line", "parallel", 1),
    "collinear": ("line_to_line", "collinear", 2),
}
_CALL = re.compile(r"^\s*(\w+)\s*\(\s*([\w.]+)\s*,\s*([\w.]+)\s*\)\s*$")
_ANY_CALL = re.compile(r"[^,\s][^,(]*\([^)]*\)|[^,\s][^,]*")


class TaskError(ValueError):
    pass


@dataclass(frozen=True)
class ConstraintSpec:
    form: str  # point_to_point | point_to_line | parallel | collinear
    tool: str  # e.g. hammer.face_center
    target: str  # e.g. nail.top

    @property
    def kind(self) -> str:
        return FORMS[self.form][0]

    @property
    def variant(self) -> str:
        return FORMS[self.form][1]

    @property
    def dim(self) -> int:
        return FORMS[self.form][2]

    @property
    def name(self) -> str:
        return self.kind

    def node_keys(self) -> list[str]:
        """Truth point names in graph-node order (PP: tool, target; LL: tool a, b, target a, b)."""
        def line(f: str) -> list[str]:
            return [f"{f}.from", f"{f}.to"]

        if self.kind == "point_to_point":
            return [self.tool, self.target]
        if self.kind == "point_to_line":
            return [self.tool, *line(self.target)]
        return [*line(self.tool), *line(self.target)]

    def error(self, nodes_px: np.ndarray) -> np.ndarray:
        """psi of this constraint on node pixels (..., k, 2) -> (..., dim)."""
        y = np.asarray(nodes_px, dtype=np.float64)
        if self.form == "point_to_point":
            return geometry.psi_point_to_point(y[..., 0, :], y[..., 1, :])
        if self.form == "point_to_line":
            return geometry.psi_point_to_line(y[..., 0, :], y[..., 1, :], y[..., 2, :])
        if self.form == "parallel":
            return geometry.psi_parallel(y[..., 0, :], y[..., 1, :], y[..., 2, :], y[..., 3, :])
        return geometry.psi_collinear(y[..., 0, :], y[..., 1, :], y[..., 2, :], y[..., 3, :])


@dataclass(frozen=True)
class TaskSpec:
    name: str
    constraints: tuple[ConstraintSpec, ...]

    @property
    def dim_per_camera(self) -> int:
        return sum(c.dim for c in self.constraints)

    def truth_blocks(self, truth: Truth, cameras: list[str] | None = None) -> list[ConstraintBlock]:
        """The error blocks computed from ground truth (the oracle), per camera and constraint."""
        blocks = []
        for cam in cameras or sorted(truth.points_px):
            px = truth.points_px[cam]
            for c in self.constraints:
                try:
                    nodes = np.stack([np.asarray(px[k])[:2] for k in c.node_keys()])
                except KeyError as e:
                    raise TaskError(f"truth has no point {e.args[0]!r} in camera {cam!r}") from e
                blocks.append(ConstraintBlock(
                    name=c.name, kind=c.kind, camera=cam, error=c.error(nodes),
                    pixels=nodes, scores=np.ones(1),
                ))
        return blocks


def parse_constraint(text: str) -> ConstraintSpec:
    m = _CALL.match(text)
    if not m:
        raise TaskError(f"cannot parse constraint {text!r}; expected form(tool.feature, target.feature)")
    form, tool, target = m.groups()
    if form not in FORMS:
        raise TaskError(f"unknown constraint form {form!r}; known: {sorted(FORMS)}")
    for f in (tool, target):
        if "." not in f:
            raise TaskError(f"feature {f!r} must be object.name, e.g. hammer.face_center")
    return ConstraintSpec(form, tool, target)


def parse_tasks(text: str) -> dict[str, TaskSpec]:
    raw = yaml.safe_load(text)
    if not isinstance(raw, dict) or not raw:
        raise TaskError("a task file maps task names to lists of constraints")
    out = {}
    for name, items in raw.items():
        if not isinstance(items, list) or not items:
            raise TaskError(f"task {name!r} must list at least one constraint")
        # a YAML flow list splits "f(a, b)" at its comma; rejoin, then split between calls
        joined = ", ".join(str(i) for i in items)
        parts = [m.group(0).strip() for m in _ANY_CALL.finditer(joined)]
        out[str(name)] = TaskSpec(str(name), tuple(parse_constraint(p) for p in parts))
    return out


def available_tasks() -> list[str]:
    folder = resources.files("covgs_shared") / "tasks"
    names: list[str] = []
    for f in folder.iterdir():
        if f.name.endswith(".yaml"):
            names += list(parse_tasks(f.read_text()))
    return sorted(names)


def load_task(name_or_path: str) -> TaskSpec:
    """A shipped task by name (``hammering``), or the single task of a YAML file."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") and p.exists():
        tasks = parse_tasks(p.read_text())
        if len(tasks) != 1:
            raise TaskError(f"{p} defines {len(tasks)} tasks; name one with file.yaml:name")
        return next(iter(tasks.values()))
    folder = resources.files("covgs_shared") / "tasks"
    for f in folder.iterdir():
        if f.name.endswith(".yaml"):
            tasks = parse_tasks(f.read_text())
            if name_or_path in tasks:
                return tasks[name_or_path]
    raise TaskError(f"unknown task {name_or_path!r}; known: {available_tasks()}")
