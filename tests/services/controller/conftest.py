"""Fixtures of the controller tests (helpers in uvs_testlib.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from uvs_testlib import Procs, Watch


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    yield ps
    ps.stop_all()


@pytest.fixture
def watch(router) -> Iterator[Watch]:
    w = Watch(router.args())
    yield w
    w.close()
