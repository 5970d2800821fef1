"""A training runner for the trainer that writes a *real* (untrained) task model at once:
``COVGS_TRAINER_RUNNER=perception_runner:train``, with this folder on ``PYTHONPATH``.

It has the contract of ``covgs_perception.learn.train.train`` (see ``covgs_trainer.runners``)
and skips the learning: the model is what ``covgs_perception.learn.model`` builds before the
first step, saved with ``TaskModel.save``, so ``load_model`` reads it and ``select`` runs. The
hyperparameter ``model_id`` becomes the model's id, so a test knows which model it will see.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any


class TrainingStopped(Exception):
    pass


@dataclass
class TrainConfig:
    task: str = "hammering"
    model_id: str = ""
    seed: int = 0

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        unknown = sorted(set(d) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"unknown hyperparameters: {', '.join(unknown)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrainCallbacks:
    on_progress: Callable[[int, int], None] | None = None
    on_metric: Callable[[str, float, int], None] | None = None
    on_log: Callable[[str], None] | None = None
    should_stop: Callable[[], bool] | None = None


@dataclass
class TrainResult:
    model_path: Path
    metrics: dict[str, float]


#: a small architecture (the default run-time sizes cost ~4x more per frame): fast selection
SMALL = {"hidden": 16, "z_dim": 8, "mp_steps": 1, "run_keypoints": 60, "run_nodes": 12,
         "run_lines": 12}


def make_model(path: str | Path, model_id: str | None = None, seed: int = 0,
               task: str = "hammering", small: bool = True) -> str:
    """Save an untrained task model (the real format and architecture) at ``path``; its id.

    ``small=False`` keeps the default ModelConfig and the default ensemble size, which cost
    what a trained default model costs.
    """
    import torch
    from covgs_perception.learn.model import ModelConfig, TaskModel, build_functions, new_info
    from covgs_perception.learn.train import TrainConfig as RealConfig
    from covgs_shared.task import load_task

    spec = load_task(task)
    cfg = ModelConfig(**SMALL) if small else ModelConfig()
    members = 1 if small else RealConfig().ensemble
    torch.manual_seed(seed)
    info = new_info({"untrained": True, "seed": seed})
    if model_id:
        info["model_id"] = model_id
    TaskModel(spec, cfg, build_functions(spec, cfg, members), info).save(path)
    return str(info["model_id"])


def train(config: TrainConfig, datasets: list[str | Path], out: str | Path,
          callbacks: TrainCallbacks | None = None, checkpoint: str | Path | None = None,
          resume: bool = False) -> TrainResult:
    cb = callbacks or TrainCallbacks()
    path = Path(out)
    mid = make_model(path, model_id=config.model_id or None, seed=config.seed, task=config.task)
    if cb.on_progress:
        cb.on_progress(1, 1)
    if cb.on_log:
        cb.on_log(f"wrote untrained model {mid} to {path}")
    return TrainResult(model_path=path, metrics={"steps": 0.0})
