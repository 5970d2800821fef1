"""Making the task error's mixed units comparable, so that one gain and one tolerance work.

A GeometricError stacks pixel errors (point-to-point, point-to-line, collinear) and sines
(line-to-line parallel). Each block is divided by a per-form scale:

- pixel forms: the camera's focal length f in pixels (mean of fx, fy), so ``e / f`` is the
  tangent of the visual angle, about radians for small errors;
- ``parallel``: 1, since the sine of the angle between the lines is already about radians.

Every component of the normalised error is then "an angle seen by a camera", and a 1-pixel
error weighs like a 1/f rad misalignment of the lines. The focal lengths come from the
robot's description (``covgs/<robot>/describe``); a form's scale may be overridden
(``--scale point_to_point=200`` divides PP errors by 200 pixels, whatever the camera).

Pure: no zenoh.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from covgs_shared.messages import ConstraintBlock, GeometricError

DEFAULT_FOCAL_PX = 500.0
FORMS = ("point_to_point", "point_to_line", "parallel", "collinear")
#: the weights of the controller's budget merit by default (``--best-weights``): the parallel
#: constraints' sines left out (session 37; the controller README)
DEFAULT_BEST_WEIGHTS = {"parallel": 0.0}


def block_form(block: ConstraintBlock) -> str:
    """The constraint form of a block: line-to-line blocks are parallel (1 sine) or collinear."""
    if block.kind == "line_to_line":
        return "parallel" if block.error.shape[0] == 1 else "collinear"
    return block.kind


def parse_forms(text: str, what: str = "scale", allow_zero: bool = False) -> dict[str, float]:
    """``"point_to_point=500,parallel=1"`` -> {form: value}; each value positive (or, with
    ``allow_zero``, not negative). ``what`` names the values in the errors."""
    out: dict[str, float] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        form, sep, value = item.partition("=")
        form = form.strip()
        if not sep or form not in FORMS:
            raise ValueError(f"bad {what} {item!r}: expected FORM=VALUE with FORM in {FORMS}")
        v = float(value)
        if not (v >= 0 if allow_zero else v > 0):
            raise ValueError(f"{what} of {form} must be {'>= 0' if allow_zero else 'positive'}")
        out[form] = v
    return out


def parse_scales(text: str) -> dict[str, float]:
    """``"point_to_point=500,parallel=1"`` -> {form: divisor}."""
    return parse_forms(text, "scale")


def parse_weights(text: str) -> dict[str, float]:
    """``"parallel=0"`` -> {form: weight >= 0}."""
    return parse_forms(text, "weight", allow_zero=True)


def format_forms(values: Mapping[str, float]) -> str:
    """{form: value} -> ``"form=value,..."`` (sorted), what :func:`parse_forms` reads."""
    return ",".join(f"{k}={v:g}" for k, v in sorted(values.items()))


def form_weights(msg: GeometricError, weights: Mapping[str, float]) -> np.ndarray:
    """One weight per component of ``msg.error`` (m,): its block's form's ``weights[form]``,
    1 for a form not named (and for every component of a message without blocks)."""
    if not msg.blocks:
        return np.ones(np.asarray(msg.error).reshape(-1).shape[0])
    return np.concatenate([np.full(b.error.shape[0], float(weights.get(block_form(b), 1.0)))
                           for b in msg.blocks])


@dataclass
class ErrorScaling:
    """Divisors per block: ``overrides[form]`` if given, else f of the camera for pixels, 1 for
    sines. ``focal``: camera name -> focal length in pixels."""

    focal: Mapping[str, float] = field(default_factory=dict)
    default_focal: float = DEFAULT_FOCAL_PX
    overrides: Mapping[str, float] = field(default_factory=dict)

    def divisor(self, block: ConstraintBlock) -> float:
        form = block_form(block)
        if form in self.overrides:
            return float(self.overrides[form])
        if form == "parallel":
            return 1.0
        return float(self.focal.get(block.camera, self.default_focal))

    def normalise(self, msg: GeometricError) -> np.ndarray:
        """The normalised error (m,). Without blocks, ``msg.error`` is taken as pixels."""
        if not msg.blocks:
            return np.asarray(msg.error, dtype=np.float64) / self.default_focal
        return np.concatenate([b.error / self.divisor(b) for b in msg.blocks])

    @staticmethod
    def focal_from_K(K: np.ndarray) -> float:
        return 0.5 * (float(K[0, 0]) + float(K[1, 1]))
