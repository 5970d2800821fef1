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

Input: ``covgs eval trials --json`` files (``--budget 0``, or from before session 25).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from covgs_controller.metrics import TrialErrors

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


def replay_trial(d: dict[str, Any], budget: float, period: float, window: int,
                 max_angle: float) -> Replayed:
    """One record of ``details`` replayed with ``budget`` seconds (see the module doc)."""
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
    j = best_window_frame(d["error_norms"], d["phases"], window, before)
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
    p.add_argument("records", nargs="+", help="covgs eval trials --json files, without a budget")
    p.add_argument("--budget", type=float, default=29.0, help="the controller's budget (s)")
    p.add_argument("--best-window", type=int, default=9, help="the controller's --best-window")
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
        if cfg.get("budget"):
            p.error(f"{path}: recorded with a budget ({cfg['budget']:g} s); replay needs one without")
        period, max_angle = float(cfg.get("period", 0.1)), float(cfg.get("max_angle_deg", 10.0))
        for res in data["results"]:
            rows = [replay_trial(d, ns.budget, period, ns.best_window, max_angle)
                    for d in res["details"]]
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
    print(f"all: successes {total[1]} -> {total[2]} of {total[0]} (budget {ns.budget:g} s, "
          f"window {ns.best_window})")
    if ns.json:
        Path(ns.json).write_text(json.dumps({"budget": ns.budget, "best_window": ns.best_window,
                                             "results": out}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
