"""Hammer, nail and task files: the shipped ones load, bad ones are refused by name, and the
arm reaches the goal for every grasp in each hammer's range."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from covgs_shared.task import load_task
from covgs_sim.hammers import (
    HAMMERS_DIR,
    SpecError,
    list_hammers,
    load_hammer,
    load_nail,
)
from covgs_sim.scene import Grasp, Scene


@pytest.mark.parametrize("name", ["A", "B", "C", "D"])
def test_shipped_hammer_loads(name: str) -> None:
    h = load_hammer(name)
    assert h.name == name
    assert h.split == ("test" if name == "D" else "train")
    assert h.urdf.is_file()
    face, axis = h.keypoint("face_center"), h.keypoint("head_axis")
    assert face.at is not None and not face.is_line and face.radius > 0
    assert axis.is_line and axis.radius > 0
    # the face sits at the 'to' end of the head axis: the head axis points out of the face
    assert axis.end is not None
    np.testing.assert_allclose(axis.end, face.at)
    assert h.grasp is not None and h.grasp.roll_deg[0] < h.grasp.roll_deg[1]
    for png in h.folder.glob("*.png"):
        assert png.stat().st_size < 100_000  # small committed textures


def test_hammers_differ_and_d_borrows() -> None:
    assert list_hammers() == ["A", "B", "C", "D"]
    objs = {n: {p.name: p.read_bytes() for p in (HAMMERS_DIR / n).glob("*.obj")} for n in "ABCD"}
    pngs = {n: {p.name: p.read_bytes() for p in (HAMMERS_DIR / n).glob("*.png")} for n in "ABCD"}
    # shapes: A, B, C pairwise different; D = head of A + handle of C
    for a, b in itertools.combinations("ABC", 2):
        assert objs[a]["head.obj"] != objs[b]["head.obj"] and objs[a]["handle.obj"] != objs[b]["handle.obj"]
        assert pngs[a] != pngs[b]
    assert objs["D"]["head.obj"] == objs["A"]["head.obj"]
    assert objs["D"]["handle.obj"] == objs["C"]["handle.obj"]
    assert pngs["D"] == pngs["B"]


def test_load_by_path_and_errors(tmp_path: Path) -> None:
    h = load_hammer(HAMMERS_DIR / "B" / "hammer.yaml")
    assert h.name == "B"
    assert load_hammer(HAMMERS_DIR / "C").name == "C"
    with pytest.raises(SpecError, match="no hammer 'Z'"):
        load_hammer("Z")
    bad = tmp_path / "hammer.yaml"
    (tmp_path / "h.urdf").write_text("<robot name='x'/>")
    bad.write_text("name: X\nurdf: h.urdf\nkeypoints:\n  face_center: {at: [0, 0], radius: 0.01}\n"
                   "grasp: {from: [0,0,0], to: [0,0,0.1]}\n")
    with pytest.raises(SpecError, match=r"face_center\.at"):
        load_hammer(bad)
    bad.write_text("name: X\nurdf: h.urdf\nkeypoints:\n  face_center: {at: [0, 0, 0], radius: 0.01}\n")
    with pytest.raises(SpecError, match="grasp"):
        load_hammer(bad)


def test_nail_and_task() -> None:
    nail = load_nail()
    assert set(nail.keypoints) == {"top", "axis"}
    assert nail.keypoint("axis").is_line
    # the task file is shared (covgs_shared/tasks); its names must exist on the shipped objects
    t = load_task("hammering")
    hammer = load_hammer("A")
    for c in t.constraints:
        for feature in (c.tool, c.target):
            obj, name = feature.split(".", 1)
            spec = hammer if obj == "hammer" else nail
            assert name in spec.keypoints, feature


@pytest.mark.slow
def test_goal_reachable_for_every_grasp() -> None:
    """IK reaches face-on-nail, head axis along the nail, head above it: grasp range corners
    and centre of all four hammers."""
    scene = Scene(hammer="A", render_size=(64, 48))
    try:
        for name in "ABCD":
            scene.set_hammer(name)
            g = scene.hammer_spec.grasp
            assert g is not None
            length = float(np.linalg.norm(g.end - g.start))
            for off, roll in itertools.product([0.0, length / 2, length], [g.roll_deg[0], 0.0, g.roll_deg[1]]):
                scene.reset(0, grasp=Grasp(off, roll))
                q = scene.goal_q()
                assert np.all(q >= scene.lower) and np.all(q <= scene.upper)
                scene.set_q(q)
                tr = scene.truth()
                w = tr.points_world
                assert np.linalg.norm(w["hammer.face_center"] - w["nail.top"]) < 1e-3, (name, off, roll)
                d_h = w["hammer.head_axis.to"] - w["hammer.head_axis.from"]
                d_n = w["nail.axis.to"] - w["nail.axis.from"]
                cos = abs(d_h @ d_n) / np.linalg.norm(d_h) / np.linalg.norm(d_n)
                assert cos > math.cos(math.radians(0.5))
                assert w["hammer.head_axis.from"][2] > w["nail.top"][2]  # head above the nail
    finally:
        scene.close()
