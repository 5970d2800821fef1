"""The label report: the demonstrations' labels measured against the synthetic truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from covgs_perception.learn.label_report import KINDS, label_quality, labels_main
from covgs_perception.learn.train import TrainConfig
from synth import SynthDataset, write_folder

SMALL = {"max_keypoints": 96, "frame_stride": 2, "orb_grid": [4, 3], "context": 0,
         "line_pixels": False, "label_line_nodes": "always"}


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("ds")
    return [write_folder(SynthDataset(h, 3, length=32, seed=i), root / h)
            for i, h in enumerate("AB")]


def test_the_report_counts_labelled_frames_and_the_right_ones(folders: list[Path],
                                                               tmp_path: Path) -> None:
    cfg = TrainConfig.from_dict({**SMALL, "cache_dir": str(tmp_path / "c")})
    rep = label_quality(cfg, [str(f) for f in folders])["hammers"]
    assert set(rep) == {"A", "B"}
    for h, r in rep.items():
        assert r["frames"] > 0
        for k in KINDS:
            assert 0.0 <= r[k]["frames"] <= 1.0, (h, k)
        # the synthetic scene's labels, as the mining tests find them: mostly right
        assert r["pp_tool"]["frames"] > 0.1 and r["pp_tool"]["right"] >= 0.7, r["pp_tool"]
        assert r["pp_target"]["right"] >= 0.7, r["pp_target"]
        # every frame with a tool line has its ends among the line nodes
        assert r["ll_tool_nodes"]["frames"] >= r["ll_tool"]["frames"]
    off = label_quality(TrainConfig.from_dict({**SMALL, "label_line_nodes": "off",
                                               "cache_dir": str(tmp_path / "c")}),
                        [str(f) for f in folders])["hammers"]
    assert all(off[h]["ll_tool_nodes"]["frames"] == 0.0 for h in off)
    assert all(np.isnan(off[h]["ll_tool_nodes"]["right"]) for h in off)


def test_the_command_writes_json_and_names_a_bad_field(folders: list[Path], tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(SMALL))
    out = tmp_path / "r.json"
    base = ["--dataset", *map(str, folders), "--config", str(cfg), "--cache-dir",
            str(tmp_path / "c")]
    assert labels_main([*base, "--json", str(out)]) == 0
    assert "| A |" in capsys.readouterr().out
    assert set(json.loads(out.read_text())["hammers"]) == {"A", "B"}
    assert labels_main([*base, "--set", "label_line_nodes=maybe"]) == 2
    assert "label_line_nodes" in capsys.readouterr().err
