"""``covgs model``: a model file described, and model files merged into one ensemble."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from covgs_perception.learn.model import (
    ModelConfig,
    TaskModel,
    build_functions,
    feature_tensors,
    load_model,
)
from covgs_perception.learn.model_cli import main
from covgs_shared.task import load_task
from synth import SynthDataset


def _saved(path: Path, seed: int, members: int = 1, hidden: int = 32,
           datasets: tuple[str, ...] = ("human-A",)) -> Path:
    task = load_task("hammering")
    cfg = ModelConfig(hidden=hidden, run_keypoints=60, vote=0.0)
    torch.manual_seed(seed)
    info = {"model_id": f"m{seed}", "dataset_names": list(datasets),
            "datasets": [f"hash-{d}" for d in datasets], "objects": ["A"],
            "config": {"seed": seed, "steps": 7}, "metrics": {"loss/order_total": 1.5}}
    return TaskModel(task, cfg, build_functions(task, cfg, members), info).save(path)


def test_merge_writes_the_ensemble_of_the_files_and_info_describes_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _saved(tmp_path / "a.pt", 1, members=2)
    b = _saved(tmp_path / "b.pt", 2, datasets=("human-A", "human-B"))
    out = tmp_path / "ab.pt"
    assert main(["merge", str(a), str(b), "--out", str(out)]) == 0
    merged, ma, mb = load_model(out), load_model(a), load_model(b)
    assert merged.n_members == 3
    img = np.ascontiguousarray(next(iter(SynthDataset("A", 1).frames(0))).images["cam0"])
    tensors = feature_tensors(merged.features(img))
    for fm, fa, fb in zip(merged._fns, ma._fns, mb._fns, strict=True):
        _, sm = fm.node_inputs(*tensors)
        _, sa = fa.node_inputs(*tensors)
        _, sb = fb.node_inputs(*tensors)
        torch.testing.assert_close(sm, (2 * sa + sb) / 3)  # the mean over the three members
    capsys.readouterr()
    assert main(["info", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["members"] == 3 and d["parts"] == ["m1", "m2"]
    assert d["dataset_names"] == ["human-A", "human-B"]  # what either part learned from
    assert d["constraints"] == ["point_to_point", "line_to_line"]
    assert d["config_changed"] == {"seed": 1, "steps": 7}  # the first part's settings
    assert main(["info", str(a)]) == 0
    text = capsys.readouterr().out
    assert "members     2" in text and "sha256 hash-human-A" in text and "seed=1" in text


def test_model_files_that_cannot_be_merged_or_read_are_refused_by_name(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = _saved(tmp_path / "a.pt", 1)
    other = _saved(tmp_path / "small.pt", 2, hidden=8)
    junk = tmp_path / "notes.txt"
    junk.write_text("not a model")
    out = tmp_path / "out.pt"
    assert main(["merge", str(a), str(other), "--out", str(out)]) == 2
    assert "architecture" in capsys.readouterr().err
    assert main(["merge", str(a), str(junk), "--out", str(out)]) == 2
    assert f"{junk} is not a covgs task model" in capsys.readouterr().err
    assert main(["merge", str(a), str(tmp_path / "gone.pt"), "--out", str(out)]) == 2
    assert "no such model file" in capsys.readouterr().err
    assert main(["merge", str(a), "--out", str(out)]) == 2
    assert "two or more" in capsys.readouterr().err
    assert main(["info", str(junk)]) == 2
    assert not out.exists()
