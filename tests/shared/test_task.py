from __future__ import annotations

import numpy as np
import pytest
from covgs_shared.messages import Truth
from covgs_shared.task import TaskError, available_tasks, load_task, parse_tasks


def test_hammering_task_as_the_issue_writes_it():
    t = load_task("hammering")
    assert [(c.form, c.kind, c.tool, c.target) for c in t.constraints] == [
        ("point_to_point", "point_to_point", "hammer.face_center", "nail.top"),
        ("parallel", "line_to_line", "hammer.head_axis", "nail.axis"),
    ]
    assert t.dim_per_camera == 3
    assert "hammering" in available_tasks()


def test_task_file_by_path(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("screw: [point_to_line(driver.tip, screw.axis), collinear(driver.shaft, screw.axis)]\n")
    t = load_task(str(p))
    assert t.name == "screw" and t.dim_per_camera == 3


@pytest.mark.parametrize("text, match", [
    ("x: [spin(a.b, c.d)]", "unknown constraint form"),
    ("x: [point_to_point(a, c.d)]", "object.name"),
    ("x: []", "at least one"),
    ("- a", "maps task names"),
])
def test_bad_task_files(text, match):
    with pytest.raises(TaskError, match=match):
        parse_tasks(text)
    with pytest.raises(TaskError, match="unknown task"):
        load_task("juggling")


def test_truth_blocks_are_the_oracle_errors():
    px = {
        "hammer.face_center": [100, 100, 1], "nail.top": [110, 90, 1],
        "hammer.head_axis.from": [100, 50, 1], "hammer.head_axis.to": [100, 100, 1],
        "nail.axis.from": [110, 90, 1], "nail.axis.to": [110, 190, 1],
    }
    truth = Truth(points_world={}, points_px={"left": {k: np.array(v, float) for k, v in px.items()}})
    blocks = load_task("hammering").truth_blocks(truth)
    assert [b.kind for b in blocks] == ["point_to_point", "line_to_line"]
    np.testing.assert_allclose(blocks[0].error, [10, -10])
    np.testing.assert_allclose(blocks[1].error, [0], atol=1e-12)
    assert blocks[1].pixels.shape == (4, 2)
