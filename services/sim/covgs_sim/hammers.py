"""Hammers and nails as data: loading ``hammer.yaml`` and ``nail.yaml`` (task files are in
``covgs_shared.task``).

Conventions: keypoint coordinates are metres in the object's URDF root link frame. A point
keypoint has ``at``; a line keypoint has ``from`` and ``to``. Truth names them ``obj.name``
(point) and ``obj.name.from`` / ``obj.name.to`` (line); radii are keyed ``obj.name``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from covgs_sim import ASSETS

HAMMERS_DIR = ASSETS / "hammers"
NAIL_DIR = ASSETS / "nail"


class SpecError(ValueError):
    """A hammer, nail or task file that cannot be used; the message names file and field."""


@dataclass(frozen=True)
class Keypoint:
    """A named point (``at``) or line (``start``/``end``, from the file's ``from``/``to``).

    Shapes: ``at``, ``start``, ``end`` are (3,) float64, root link frame, metres.
    """

    name: str
    radius: float
    at: np.ndarray | None = None
    start: np.ndarray | None = None
    end: np.ndarray | None = None

    @property
    def is_line(self) -> bool:
        return self.at is None

    def points(self) -> dict[str, np.ndarray]:
        """Truth-style sub-names -> point: ``{"": at}`` or ``{".from": start, ".to": end}``."""
        if self.at is not None:
            return {"": self.at}
        assert self.start is not None and self.end is not None
        return {".from": self.start, ".to": self.end}


@dataclass(frozen=True)
class GraspRange:
    """Where a gripper may hold the handle: a segment (root frame) and a roll range about it."""

    start: np.ndarray  # (3,)
    end: np.ndarray  # (3,)
    roll_deg: tuple[float, float]

    @property
    def axis(self) -> np.ndarray:
        d = self.end - self.start
        return np.asarray(d / np.linalg.norm(d))


@dataclass(frozen=True)
class ObjectSpec:
    """What a hammer or nail file says. ``folder`` is where the URDF and textures live."""

    name: str
    urdf: Path
    folder: Path
    keypoints: dict[str, Keypoint]
    split: str = "train"
    grasp: GraspRange | None = None
    place_xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))
    place_yaw_deg: float = 0.0
    source: Path | None = None  # the yaml file

    def keypoint(self, name: str) -> Keypoint:
        try:
            return self.keypoints[name]
        except KeyError:
            raise SpecError(f"{self.name} has no keypoint {name!r} "
                            f"(it has {sorted(self.keypoints)})") from None


HammerSpec = ObjectSpec
NailSpec = ObjectSpec


def _vec3(v: Any, where: str) -> np.ndarray:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise SpecError(f"{where} must be three finite numbers, got {v!r}")
    return arr


def _load_object(path: Path, kind: str) -> ObjectSpec:
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise SpecError(f"cannot read {kind} file {path}: {e}") from e
    if not isinstance(doc, dict):
        raise SpecError(f"{path}: expected a mapping at the top level")
    where = str(path)
    for req in ("name", "urdf", "keypoints"):
        if req not in doc:
            raise SpecError(f"{where}: missing field {req!r}")
    folder = path.parent
    urdf = (folder / str(doc["urdf"])).resolve()
    if not urdf.is_file():
        raise SpecError(f"{where}: urdf {urdf} does not exist")
    kps: dict[str, Keypoint] = {}
    raw = doc["keypoints"]
    if not isinstance(raw, dict) or not raw:
        raise SpecError(f"{where}: keypoints must be a non-empty mapping")
    for name, kp in raw.items():
        w = f"{where}: keypoints.{name}"
        if not re.match(r"^[A-Za-z0-9_]+$", str(name)):
            raise SpecError(f"{w}: name must be letters, digits or _")
        if not isinstance(kp, dict) or "radius" not in kp:
            raise SpecError(f"{w}: needs a radius")
        radius = float(kp["radius"])
        if not radius > 0:
            raise SpecError(f"{w}: radius must be positive")
        if "at" in kp:
            kps[name] = Keypoint(name, radius, at=_vec3(kp["at"], f"{w}.at"))
        elif "from" in kp and "to" in kp:
            a, b = _vec3(kp["from"], f"{w}.from"), _vec3(kp["to"], f"{w}.to")
            if np.linalg.norm(b - a) < 1e-6:
                raise SpecError(f"{w}: from and to coincide")
            kps[name] = Keypoint(name, radius, start=a, end=b)
        else:
            raise SpecError(f"{w}: needs 'at' (a point) or 'from' and 'to' (a line)")
    grasp = None
    if "grasp" in doc:
        g = doc["grasp"]
        w = f"{where}: grasp"
        if not isinstance(g, dict) or not {"from", "to"} <= g.keys():
            raise SpecError(f"{w}: needs from and to")
        roll = g.get("roll_deg", [0.0, 0.0])
        if not isinstance(roll, list | tuple) or len(roll) != 2 or float(roll[0]) > float(roll[1]):
            raise SpecError(f"{w}.roll_deg must be [low, high]")
        a, b = _vec3(g["from"], f"{w}.from"), _vec3(g["to"], f"{w}.to")
        if np.linalg.norm(b - a) < 1e-6:
            raise SpecError(f"{w}: from and to coincide")
        grasp = GraspRange(a, b, (float(roll[0]), float(roll[1])))
    elif kind == "hammer":
        raise SpecError(f"{where}: missing field 'grasp'")
    split = str(doc.get("split", "train"))
    if kind == "hammer" and split not in ("train", "test"):
        raise SpecError(f"{where}: split must be train or test, got {split!r}")
    place = doc.get("place", {}) or {}
    return ObjectSpec(
        name=str(doc["name"]), urdf=urdf, folder=folder.resolve(), keypoints=kps, split=split,
        grasp=grasp, place_xyz=_vec3(place.get("xyz", [0.0, 0.0, 0.0]), f"{where}: place.xyz"),
        place_yaw_deg=float(place.get("yaw_deg", 0.0)), source=path.resolve(),
    )


def _resolve(name_or_path: str | Path, base: Path, filename: str, kind: str) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.is_file():
        if not p.is_file():
            raise SpecError(f"{kind} file {p} does not exist")
        return p
    if p.is_dir() and (p / filename).is_file():
        return p / filename
    cand = base / str(name_or_path) / filename
    if cand.is_file():
        return cand
    known = ", ".join(list_hammers()) if kind == "hammer" else "nail"
    raise SpecError(f"no {kind} {str(name_or_path)!r}: give a shipped name ({known}) "
                    f"or a path to a {filename}")


def load_hammer(name_or_path: str | Path) -> HammerSpec:
    """A shipped hammer by name (``A``..``D``), a folder holding ``hammer.yaml``, or its path."""
    return _load_object(_resolve(name_or_path, HAMMERS_DIR, "hammer.yaml", "hammer"), "hammer")


def load_nail(name_or_path: str | Path | None = None) -> NailSpec:
    """The shipped nail (``None`` or ``"nail"``), or a path to a ``nail.yaml`` or its folder."""
    if name_or_path is None or str(name_or_path) == "nail":
        return _load_object(NAIL_DIR / "nail.yaml", "nail")
    p = Path(name_or_path)
    path = p / "nail.yaml" if p.is_dir() else p
    if not path.is_file():
        raise SpecError(f"nail file {path} does not exist")
    return _load_object(path, "nail")


def list_hammers() -> list[str]:
    """Names of the shipped hammers."""
    return sorted(d.name for d in HAMMERS_DIR.iterdir() if (d / "hammer.yaml").is_file())


