"""The self-mask evaluation: the same robot motions selected with and without the robot's
own pixels, judged against the simulator's truth."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from covgs_perception.learn.model import load_model
from covgs_perception.learn.self_mask_eval import evaluate_self_mask, main

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from perception_runner import make_model  # noqa: E402


@pytest.fixture(scope="module")
def model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("m") / "m.pt"
    make_model(path, seed=1)
    return path


def test_with_the_mask_no_tool_choice_lies_on_the_robot(model_file: Path) -> None:
    models = {}
    for mode in ("plain", "masked"):
        m = load_model(model_file)
        # each frame's own pick (no vote that could follow a choice onto the robot)
        m.set_run_time(vote="0", self_mask="1" if mode == "masked" else "0")
        models[mode] = m
    rep = evaluate_self_mask(models, "A", 7000, 1, frames=(20, 20))
    kinds = ("point_to_point", "line_to_line")
    for mode in ("plain", "masked"):
        for kind in kinds:
            r = rep[mode][kind]
            assert r["frames"] == 40  # 20 frames, two cameras
            assert 0.0 <= r["acc"] <= r["tool"] <= 1.0
    # the arm holds some of the features unmasked, none masked, and no choice lies there
    assert rep["plain"]["features_on_robot"] > 0.01
    assert rep["masked"]["features_on_robot"] == 0.0
    assert all(rep["masked"][k]["tool_on_robot"] == 0.0 for k in kinds)


def test_the_command_names_a_bad_hammer_and_writes_json(model_file: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    assert main(["--model", str(model_file), "--hammers", "Z"]) == 2
    assert "--hammers" in capsys.readouterr().err
    assert main(["--model", str(model_file), "--set", "colour=red"]) == 2
    assert "colour" in capsys.readouterr().err
    out = tmp_path / "r.json"
    assert main(["--model", str(model_file), "--hammers", "B", "--episodes", "1",
                 "--set", "vote=0", "--json", str(out)]) == 0
    assert "| B | point_to_point |" in capsys.readouterr().out
    assert set(json.loads(out.read_text())["hammers"]["B"]) == {"plain", "masked"}
