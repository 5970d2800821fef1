"""The service's command line: run-time settings are checked before it starts and reach every
model it loads."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from covgs_perception.__main__ import loader_with, main
from covgs_perception.learn.model import ModelConfig, TaskModel, build_functions
from covgs_shared.task import load_task


def test_a_bad_setting_is_refused_before_the_service_starts(capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--model", "nowhere.pt", "--set", "stick=lots", "--connect", "tcp/127.0.0.1:9"])
    assert e.value.code == 2
    assert "stick must be a number" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--model", "nowhere.pt", "--set", "run_nodes"])
    assert "KEY=VALUE" in capsys.readouterr().err


def test_the_loader_applies_the_settings_to_each_model(tmp_path: Path) -> None:
    task = load_task("hammering")
    cfg = ModelConfig(run_keypoints=60)
    torch.manual_seed(0)
    path = TaskModel(task, cfg, build_functions(task, cfg)).save(tmp_path / "m.pt")
    model = loader_with({"stick": "2", "run_instances": "64"})(str(path))
    assert isinstance(model, TaskModel)
    assert model.cfg.stick == 2.0 and model.sizes.instances == 64
    assert loader_with({})(str(path)).cfg.stick == cfg.stick
