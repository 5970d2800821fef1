"""The inference model's image history: the motion node input at run time."""

from __future__ import annotations

import numpy as np
from covgs_perception.learn.model import ModelConfig, TaskModel, build_functions
from covgs_shared.task import load_task
from synth import SynthDataset


def _model(use_motion: bool) -> TaskModel:
    task = load_task("hammering")
    cfg = ModelConfig(run_keypoints=60, use_motion=use_motion)
    return TaskModel(task, cfg, build_functions(task, cfg))


def test_motion_comes_from_the_cameras_previous_image_and_its_stamp() -> None:
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    moved = np.roll(img, 4, axis=1)
    m = _model(True)
    first = m.features(img, "cam0", 1.0)
    assert first.motion is not None and not first.motion.any()  # nothing to compare with yet
    assert not m.features(img, "cam1", 1.0).motion_or_zero().any()  # cameras apart
    fast = m.features(moved, "cam0", 1.1).motion_or_zero()
    assert np.median(fast) > 0.5
    back = m.features(img, "cam0", 1.2).motion_or_zero()  # moved back: the same speed...
    np.testing.assert_allclose(np.median(back), np.median(fast), rtol=0.2)
    slow = m.features(moved, "cam0", 1.6).motion_or_zero()  # ...over four times the time
    assert np.median(slow) < np.median(fast) - 0.3
    assert not m.features(img, "cam0", 1.0).motion_or_zero().any()  # stamp went back
    m.reset_motion()
    assert not m.features(moved, "cam0", 1.1).motion_or_zero().any()
    blocks = m.select({"cam0": img}, stamp=1.2)
    assert len(blocks) == len(m.task.constraints)


def test_a_model_without_motion_keeps_no_history() -> None:
    img = next(iter(SynthDataset("A", 1).frames(0))).images["cam0"]
    m = _model(False)
    m.features(img, "cam0", 1.0)
    assert m.features(np.roll(img, 4, axis=1), "cam0", 1.1).motion is None
