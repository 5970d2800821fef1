"""A tiny deterministic stand-in for ``covgs_perception.learn.train`` with the same contract,
for testing the job machinery: ``COVGS_TRAINER_RUNNER=trainer_fake_runner:train``.

The loss after step k is a function of k only, so a resumed run ends exactly where an
uninterrupted one does.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any


class TrainingStopped(Exception):
    pass


@dataclass
class TrainConfig:
    steps: int = 20
    lr: float = 0.1
    step_time: float = 0.01
    checkpoint_every: int = 5
    crash_at: int = 0  # SIGKILL itself after this step (0: never)
    fail_at: int = 0  # raise after this step (0: never)

    def __post_init__(self) -> None:
        if not 1 <= self.steps <= 100_000:
            raise ValueError(f"steps must be in 1..100000, got {self.steps}")
        if not 0 < self.lr <= 1:
            raise ValueError(f"lr must be in (0, 1], got {self.lr}")
        if self.step_time < 0:
            raise ValueError(f"step_time must be >= 0, got {self.step_time}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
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


def _loss(step: int, lr: float) -> float:
    return float((1.0 - lr) ** step)


def train(config: TrainConfig, datasets: list[str | Path], out: str | Path,
          callbacks: TrainCallbacks | None = None, checkpoint: str | Path | None = None,
          resume: bool = False) -> TrainResult:
    cb = callbacks or TrainCallbacks()
    ckpt = Path(checkpoint) if checkpoint else None
    start = 0
    if resume and ckpt is not None and ckpt.exists():
        start = int(json.loads(ckpt.read_text())["step"])
        if cb.on_log:
            cb.on_log(f"resumed at step {start}")

    def save(step: int) -> None:
        if ckpt is not None:
            tmp = ckpt.with_suffix(".tmp")
            tmp.write_text(json.dumps({"step": step}))
            tmp.replace(ckpt)

    print("a stray print that must land in the log, not in the event stream")
    for step in range(start, config.steps):
        if cb.should_stop and cb.should_stop():
            save(step)
            raise TrainingStopped(f"stopped at step {step}")
        time.sleep(config.step_time)
        done = step + 1
        if cb.on_metric:
            cb.on_metric("loss", _loss(done, config.lr), done)
        if cb.on_progress:
            cb.on_progress(done, config.steps)
        if cb.on_log:
            cb.on_log(f"step {done}/{config.steps} loss {_loss(done, config.lr):.6f}")
        if config.checkpoint_every and done % config.checkpoint_every == 0:
            save(done)
        if done == config.crash_at:
            os.kill(os.getpid(), signal.SIGKILL)
        if done == config.fail_at:
            raise RuntimeError(f"deliberate failure at step {done}")
    model = Path(out)
    model.write_text(json.dumps({"loss": _loss(config.steps, config.lr),
                                 "datasets": [str(d) for d in datasets]}))
    return TrainResult(model_path=model, metrics={"loss": _loss(config.steps, config.lr)})
