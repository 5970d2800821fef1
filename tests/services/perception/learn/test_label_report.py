"""The label report: the demonstrations' labels measured against the synthetic truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from covgs_perception.learn.label_report import KINDS, axis_off_deg, label_quality, labels_main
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


def test_the_report_measures_the_face_tracks(folders: list[Path], tmp_path: Path) -> None:
    cfg = TrainConfig.from_dict({**SMALL, "cache_dir": str(tmp_path / "c")})
    tracks = label_quality(cfg, [str(f) for f in folders])["tracks"]
    assert set(tracks) == {"A", "B"}
    for h, t in tracks.items():
        assert t["face_features"] > 0, h
        # the synthetic hammer is textured and moves in the image plane: its face's tracks
        # mostly hold to the end and end on the face (hammer A of the simulator: 30%, 26 px
        # up its head)
        assert t["face_tracked"] > 0.5 and t["face_end_right"] > 0.6, (h, t)
        assert abs(t["face_end_along_px"]) < 10.0, (h, t)


def test_a_lagging_track_shows_as_an_offset_up_the_head() -> None:
    from covgs_perception.learn.label_report import _track_summary

    s = _track_summary([(True, False, 20.0), (True, True, 1.0), (True, False, 30.0),
                        (False, False, float("nan"))])
    assert s["face_features"] == 4
    assert s["face_tracked"] == pytest.approx(0.75)
    assert s["face_end_right"] == pytest.approx(1 / 3)
    assert s["face_end_along_px"] == pytest.approx(20.0)


def test_the_report_measures_the_mined_goal(folders: list[Path], tmp_path: Path) -> None:
    cfg = TrainConfig.from_dict({**SMALL, "cache_dir": str(tmp_path / "c")})
    goals = label_quality(cfg, [str(f) for f in folders])["goals"]
    assert goals, "a goal per camera"
    for cam, g in goals.items():
        assert g["point_off_px"] < 5.0, (cam, g)  # the mining finds the nail's top
        # the synthetic nail stands vertical: the angle is the mined direction's from it
        assert g["direction_off_deg"] == pytest.approx(
            axis_off_deg(np.array(g["direction"]), np.zeros(2), np.array([0.0, 1.0])))
        # and this plain scene's six demonstrations still leave it some degrees off (7)
        assert 0.0 <= g["direction_off_deg"] < 10.0, (cam, g)


def test_axis_off_deg_is_unsigned_and_order_free() -> None:
    a, b = np.array([10.0, 10.0]), np.array([10.0, 40.0])  # a vertical line
    assert axis_off_deg(np.array([0.0, -1.0]), a, b) == pytest.approx(0.0)
    assert axis_off_deg(np.array([0.0, 1.0]), b, a) == pytest.approx(0.0)
    assert axis_off_deg(np.array([1.0, 0.0]), a, b) == pytest.approx(90.0)
    # the quick demo's right camera: (-0.259, -0.966) against a nail 1.06 deg off vertical
    u = np.array([-0.259, -0.966])
    assert axis_off_deg(u, np.zeros(2), np.array([0.0185, -1.0])) == pytest.approx(16.07, abs=0.05)
