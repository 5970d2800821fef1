"""Fixtures for the trainer: real ``covgs trainer`` processes (uvicorn) on free ports."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from trainer_testlib import TrainerProc, make_dataset


@pytest.fixture
def trainer_factory(tmp_path: Path) -> Iterator[Callable[..., TrainerProc]]:
    """Start trainers (``factory(**TrainerProc kwargs)``); all are stopped at the end."""
    made: list[TrainerProc] = []

    def factory(data_dir: Path | None = None, **kw: Any) -> TrainerProc:
        t = TrainerProc(data_dir or tmp_path / "data", **kw)
        made.append(t)
        return t.start()

    yield factory
    for t in made:
        t.stop()


@pytest.fixture(scope="module")
def shared_trainer(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TrainerProc]:
    """One trainer (2 workers, fake runner) for the tests that do not restart it."""
    t = TrainerProc(tmp_path_factory.mktemp("shared") / "data", workers=2).start()
    yield t
    t.stop()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("datasets"))
