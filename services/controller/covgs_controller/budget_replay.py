"""``covgs eval budget-replay``: what the controller's ``--budget`` would have made of trials
recorded without it, from their records alone (no sim, no zenoh).

A learned trial is deterministic, and the budget changes nothing before it is spent, so a
trial with budget S follows its twin without one frame for frame up to the frame
``k_S = round(S / period)``. There the controller goes back to the joints of the window's
middle frame ``j`` (see :mod:`covgs_controller.uvs`, item 5)::

    i* = argmin_i median(|E|_{i-W+1}, ..., |E|_i),   i < k_S, frames i-W+1..i all servoing
    j  = i* - W // 2

and settles. The replay judges the record's truth at frame ``j`` (``truth_series``: the
face's distance from the nail top and the axis angle) with the trial's own success test. A
trial that ended of itself before frame ``k_S`` (converged or settled: its controller stopped)
never spends the budget, and keeps its recorded end. On
session 21's 40 Table III trials it predicted each live run with the budget to 3.3 mm and
every success and failure (controller README).

With ``--best-weights`` (the controller's flag) the window's merit is ``|w * E|`` instead of
``|E|``, worked out from the record's per-constraint errors (``selection_series[kind].error``,
the root sum of squares of a kind's blocks over the cameras, in pixels or sines)::

    |w * E|^2 = |E|^2 + sum_kind (w_form^2 - 1) (error_kind / divisor_form)^2

with the divisor the controller's (``--focal`` for pixels, 1 for sines); a line-to-line
kind is taken as the ``parallel`` form. The merit changes nothing before the budget is
spent, so a record made with a budget of S0 s replays any budget up to S0.

Input: ``covgs eval trials --json`` files.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from covgs_controller.metrics import TrialErrors
from covgs_controller.scaling import (
    DEFAULT_BEST_WEIGHTS,
    DEFAULT_FOCAL_PX,
    format_forms,
    parse_weights,
)

#: phases in which the controller's servo step runs (and tracks the window)
SERVO_PHASES = ("SERVO", "CONVERGED")
#: phases a trial ends in of itself, commands zero after (records from before session 26
#: report a settle as CONVERGED)
STOPPED_PHASES = ("CONVERGED", "SETTLED")


@dataclass(frozen=True)
class Replayed:
    """One trial, recorded and replayed: distances in mm, angles in degrees."""

    trial: int
    recorded_success: bool
    recorded_distance_mm: float
    success: bool
    distance_mm: float
    angle_deg: float
    frame: int | None  # j, the frame returned to; None: no servo window before the budget
    ended_before: bool = False  # the trial stopped of itself before the budget was spent


def best_window_frame(norms: list[float | None], phases: list[str | None], window: int,
                      before: int) -> int | None:
    """The middle frame ``j`` of the servo window of least median |E| that ends before frame
    ``before``; None when no window of ``window`` consecutive servo frames does.

    Shapes: ``norms`` and ``phases`` one entry per frame since the reset (None: no state)."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    best, best_i, run = np.inf, None, 0
    for i in range(min(len(norms), len(phases), before)):
        n = norms[i]
        servo = phases[i] in SERVO_PHASES and n is not None and np.isfinite(n)
        run = run + 1 if servo else 0
        if run >= window:
            med = float(np.median([v for v in norms[i - window + 1:i + 1] if v is not None]))
            if med < best:
                best, best_i = med, i
    return None if best_i is None else best_i - window // 2


def merit_series(d: dict[str, Any], weights: dict[str, float] | None = None,
                 focal: float = DEFAULT_FOCAL_PX) -> list[float | None]:
    """The budget's merit ``|w * E|`` per frame of one record of ``details`` (see the module
    doc); ``error_norms`` itself without weights. None where a weighted kind has no error."""
    norms: list[float | None] = d["error_norms"]
    if not weights or all(w == 1.0 for w in weights.values()):
        return norms
    series = d.get("selection_series")
    if not series:
        raise ValueError(f"trial {d.get('trial')}: the record has no selection_series to weigh")
    terms = []  # (w^2 - 1, the kind's error per frame, its divisor)
    for kind, s in series.items():
        form = "parallel" if kind == "line_to_line" else kind
        w = float(weights.get(form, 1.0))
        if w != 1.0:
            terms.append((w * w - 1.0, s["error"], 1.0 if form == "parallel" else focal))
    out: list[float | None] = []
    for i, n in enumerate(norms):
        if n is None:
            out.append(None)
            continue
        sq = float(n) ** 2
        for dw, err, div in terms:
            e = err[i] if i < len(err) else None
            if e is None:
                sq = math.nan
                break
            sq += dw * (float(e) / div) ** 2
        out.append(None if math.isnan(sq) else math.sqrt(max(sq, 0.0)))
    return out


def replay_trial(d: dict[str, Any], budget: float, period: float, window: int,
                 max_angle: float, weights: dict[str, float] | None = None,
                 focal: float = DEFAULT_FOCAL_PX) -> Replayed:
    """One record of ``details`` replayed with ``budget`` seconds and the merit's ``weights``
    (see the module doc)."""
    truth = d.get("truth_series") or {}
    dist, ang = truth.get("distance_mm"), truth.get("angle_deg")
    if not dist or not ang:
        raise ValueError(f"trial {d.get('trial')}: the record has no truth_series")
    before = int(round(budget / period))
    if d.get("phase") in STOPPED_PHASES and int(d.get("steps", len(d["error_norms"]))) < before:
        return Replayed(trial=int(d["trial"]), recorded_success=bool(d["success"]),
                        recorded_distance_mm=1e3 * float(d["distance_m"]),
                        success=bool(d["success"]), distance_mm=1e3 * float(d["distance_m"]),
                        angle_deg=float(d["angle_deg"]), frame=None, ended_before=True)
    j = best_window_frame(merit_series(d, weights, focal), d["phases"], window, before)
    # no window: the controller settles where the budget finds it
    k = min(before, len(dist) - 1) if j is None else j
    dk, ak = dist[k], ang[k]
    # the trial runner's own success test
    ok = dk is not None and ak is not None and TrialErrors(
        distance_m=1e-3 * dk, radius_m=float(d["radius_m"]), angle_deg=ak,
        strike_angle_deg=float("nan")).success(max_angle)
    return Replayed(trial=int(d["trial"]), recorded_success=bool(d["success"]),
                    recorded_distance_mm=1e3 * float(d["distance_m"]), success=bool(ok),
                    distance_mm=float("nan") if dk is None else float(dk),
                    angle_deg=float("nan") if ak is None else float(ak), frame=j)


def main(argv: list[str] | None = None, prog: str = "covgs eval budget-replay") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("records", nargs="+",
                   help="covgs eval trials --json files, without a budget or with one no "
                        "earlier than --budget")
    p.add_argument("--budget", type=float, default=29.0, help="the controller's budget (s)")
    p.add_argument("--best-window", type=int, default=9, help="the controller's --best-window")
    p.add_argument("--best-weights", type=parse_weights,
                   default=format_forms(DEFAULT_BEST_WEIGHTS),
                   help="the controller's --best-weights (its default; parallel=1: the merit "
                        "|E| of the controller before session 37)")
    p.add_argument("--focal", type=float, default=DEFAULT_FOCAL_PX,
                   help="the pixel errors' divisor in the weighted merit (the controller's)")
    p.add_argument("--json", default=None, help="write the replayed trials here")
    ns = p.parse_args(sys.argv[1:] if argv is None else argv)
    if ns.budget <= 0:
        p.error(f"--budget must be > 0, got {ns.budget:g}")
    if ns.best_window < 1:
        p.error(f"--best-window must be >= 1, got {ns.best_window}")
    out: list[dict[str, Any]] = []
    total = [0, 0, 0]
    for path in ns.records:
        data = json.loads(Path(path).read_text())
        cfg = data.get("config", {})
        if cfg.get("budget") and float(cfg["budget"]) < ns.budget - 1e-9:
            p.error(f"{path}: recorded with a budget of {cfg['budget']:g} s; it replays "
                    f"budgets up to that, not {ns.budget:g} s")
        period, max_angle = float(cfg.get("period", 0.1)), float(cfg.get("max_angle_deg", 10.0))
        for res in data["results"]:
            try:
                rows = [replay_trial(d, ns.budget, period, ns.best_window, max_angle,
                                     ns.best_weights, ns.focal) for d in res["details"]]
            except (KeyError, ValueError) as exc:
                p.error(f"{path}: {exc}")
            was = sum(r.recorded_success for r in rows)
            now = sum(r.success for r in rows)
            total = [total[0] + len(rows), total[1] + was, total[2] + now]
            closer = sum(r.distance_mm < r.recorded_distance_mm for r in rows)
            print(f"{Path(path).name} {res['hammer']}: successes {was} -> {now} of {len(rows)}, "
                  f"median final distance {np.median([r.recorded_distance_mm for r in rows]):.0f} "
                  f"-> {np.median([r.distance_mm for r in rows]):.0f} mm, closer in {closer}; "
                  f"gained {[r.trial for r in rows if r.success and not r.recorded_success]}, "
                  f"lost {[r.trial for r in rows if r.recorded_success and not r.success]}")
            out.append({"record": str(path), "hammer": res["hammer"],
                        "trials": [r.__dict__ for r in rows]})
    weights = format_forms(ns.best_weights) or "all 1"
    print(f"all: successes {total[1]} -> {total[2]} of {total[0]} (budget {ns.budget:g} s, "
          f"window {ns.best_window}, weights {weights})")
    if ns.json:
        Path(ns.json).write_text(json.dumps({"budget": ns.budget, "best_window": ns.best_window,
                                             "best_weights": ns.best_weights, "results": out},
                                            indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
