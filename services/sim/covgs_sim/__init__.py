"""The covgs simulator: a PyBullet scene of a 7-DOF arm, a hammer and a nail, watched by fixed
cameras; the sim service that streams it on the bus; and the demonstration recorder."""

from pathlib import Path

ASSETS = Path(__file__).resolve().parent / "assets"

__all__ = ["ASSETS"]
