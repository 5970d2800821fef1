"""LostControllers: which controllers' late commands a bridge refuses (BRIDGE.md rule 5)."""

from __future__ import annotations

import pytest
from covgs_shared.safety import LostControllers


def test_a_lost_controller_is_refused_until_its_token_is_back() -> None:
    lost = LostControllers()
    assert "c1" not in lost
    assert lost.lost("c1")
    assert "c1" in lost and "c2" not in lost
    lost.seen("c1")
    assert "c1" not in lost
    lost.seen("never-lost")  # a token put for the first time changes nothing
    assert len(lost) == 0


def test_an_empty_source_is_never_refused_nor_recorded() -> None:
    lost = LostControllers()
    assert not lost.lost("")
    assert "" not in lost and len(lost) == 0


def test_the_memory_is_bounded_and_forgets_the_oldest() -> None:
    lost = LostControllers(memory=2)
    for c in ("a", "b", "c"):
        lost.lost(c)
    assert "a" not in lost and "b" in lost and "c" in lost
    lost.lost("b")  # lost again: the newest now, so "c" goes first
    lost.lost("d")
    assert "c" not in lost and "b" in lost and "d" in lost
    with pytest.raises(ValueError, match="memory"):
        LostControllers(memory=0)
