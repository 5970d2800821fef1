"""``covgs eval compare``: two sets of trial records, trial by trial (no sim, no zenoh).

A learned trial is deterministic given its grasp, so a change is judged on the same grasps:
each trial of ``--new`` is paired with the trial of ``--base`` of the same hammer and seed,
and the figures of each side are taken over the pairs only. Per hammer and over all pairs:

- successes, and the trials that met the success test at some frame (``success_frames > 0``);
- the share of the trials' judged frames whose choice was right, per constraint kind, over
  all their frames and split by the controller's phase (exploring: ``EXPLORE``; servoing:
  ``SERVO``, ``CONVERGED``), since the arm stands still at each probe point and a selection
  that leans on motion may fail there and not while the arm moves;
- the median final distance and angle, and in how many pairs the new trial ended closer;
- the pairs that turned into a success (gained) or out of one (lost).

Input: ``covgs eval trials --json`` files, one or several per side (a run hammer by hammer).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: phase groups of :func:`right_by_phase`: the controller's phases that each one holds
PHASE_GROUPS: dict[str, tuple[str, ...]] = {"explore": ("EXPLORE",), "servo": ("SERVO", "CONVERGED")}


@dataclass
class Side:
    """One side's trials, keyed by (hammer, seed)."""

    trials: dict[tuple[str, int], dict[str, Any]] = field(default_factory=dict)


def load_side(paths: list[str]) -> Side:
    """The trials of ``covgs eval trials --json`` files. A (hammer, seed) twice is refused:
    it would pair one grasp with two trials."""
    side = Side()
    for path in paths:
        try:
            data = json.loads(Path(path).read_text())
            results = data["results"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a trial record ({e})") from e
        for res in results:
            for d in res.get("details", []):
                try:
                    key = (str(res["hammer"]), int(d["seed"]))
                except (KeyError, TypeError, ValueError) as e:
                    raise ValueError(f"{path}: a trial without its hammer or seed ({e!r})") from e
                if key in side.trials:
                    raise ValueError(f"{path}: hammer {key[0]} seed {key[1]} is in the records twice")
                side.trials[key] = d
    return side


def right_by_phase(d: dict[str, Any], kind: str) -> dict[str, tuple[int, int]]:
    """(right, judged) frame counts of a trial's ``kind`` choice, over all frames and per
    phase group of :data:`PHASE_GROUPS`. A frame counts when its choice was judged
    (``selection_series[kind]["right"]`` not None).

    Shapes: ``selection_series[kind]["right"]`` and ``phases``: one entry per step."""
    right = ((d.get("selection_series") or {}).get(kind) or {}).get("right") or []
    phases = d.get("phases") or []
    out = {"all": [0, 0], **{g: [0, 0] for g in PHASE_GROUPS}}
    for i, r in enumerate(right):
        if r is None:
            continue
        groups = ["all"]
        ph = phases[i] if i < len(phases) else None
        groups += [g for g, members in PHASE_GROUPS.items() if ph in members]
        for g in groups:
            out[g][0] += int(bool(r))
            out[g][1] += 1
    return {g: (c[0], c[1]) for g, c in out.items()}


def _share(counts: list[tuple[int, int]]) -> float:
    right, judged = sum(c[0] for c in counts), sum(c[1] for c in counts)
    return right / judged if judged else float("nan")


def summarise(trials: list[dict[str, Any]], kinds: list[str]) -> dict[str, Any]:
    """One side's figures over ``trials`` (see the module doc)."""
    dist = [1e3 * float(d["distance_m"]) for d in trials]
    ang = [float(d["angle_deg"]) for d in trials]
    right = {}
    for k in kinds:
        counts = [right_by_phase(d, k) for d in trials]
        right[k] = {g: _share([c[g] for c in counts]) for g in ("all", *PHASE_GROUPS)}
    return {"trials": len(trials), "successes": sum(bool(d["success"]) for d in trials),
            "reached": sum(int(d.get("success_frames", 0)) > 0 for d in trials),
            "median_distance_mm": float(np.median(dist)) if dist else float("nan"),
            "median_angle_deg": float(np.median(ang)) if ang else float("nan"),
            "right": right}


def compare(base: Side, new: Side) -> dict[str, Any]:
    """The paired comparison: per hammer and ``all``, each side's :func:`summarise` over the
    pairs, how many new trials ended closer, the seeds gained and lost, and the unpaired."""
    pairs = sorted(set(base.trials) & set(new.trials))
    if not pairs:
        raise ValueError("no trial of --new has a twin in --base (the same hammer and seed)")
    kinds = sorted({k for key in pairs for side in (base, new)
                    for k in (side.trials[key].get("selection_series") or {})})
    hammers = sorted({h for h, _ in pairs})
    out: dict[str, Any] = {"kinds": kinds, "hammers": {},
                           "unpaired": {"base": sorted(set(base.trials) - set(new.trials)),
                                        "new": sorted(set(new.trials) - set(base.trials))}}
    for h in [*hammers, "all"]:
        keys = [k for k in pairs if h in ("all", k[0])]
        b = [base.trials[k] for k in keys]
        n = [new.trials[k] for k in keys]
        trio = list(zip(keys, b, n, strict=True))
        out["hammers"][h] = {
            "base": summarise(b, kinds), "new": summarise(n, kinds),
            "closer": sum(float(y["distance_m"]) < float(x["distance_m"]) for _, x, y in trio),
            "gained": [list(k) for k, x, y in trio if y["success"] and not x["success"]],
            "lost": [list(k) for k, x, y in trio if x["success"] and not y["success"]]}
    return out


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{100 * x:.0f}%"


def report(cmp: dict[str, Any]) -> str:
    """The comparison as a Markdown table, one column per hammer and one for all pairs."""
    cols = list(cmp["hammers"])
    rows: list[tuple[str, list[str]]] = []

    def row(name: str, fn: Any) -> None:
        rows.append((name, [fn(cmp["hammers"][h]) for h in cols]))

    row("pairs", lambda c: str(c["base"]["trials"]))
    row("successes", lambda c: f"{c['base']['successes']} -> {c['new']['successes']}")
    row("met the test at some frame", lambda c: f"{c['base']['reached']} -> {c['new']['reached']}")
    for k in cmp["kinds"]:
        for g, label in (("all", "frames"), ("explore", "exploring"), ("servo", "servoing")):
            row(f"{k} right ({label})", lambda c, k=k, g=g:
                f"{_pct(c['base']['right'][k][g])} -> {_pct(c['new']['right'][k][g])}")
    row("median final distance", lambda c: f"{c['base']['median_distance_mm']:.0f} -> "
        f"{c['new']['median_distance_mm']:.0f} mm")
    row("median final angle", lambda c: f"{c['base']['median_angle_deg']:.1f} -> "
        f"{c['new']['median_angle_deg']:.1f} deg")
    row("new ended closer", lambda c: f"{c['closer']} of {c['base']['trials']}")
    row("gained (seeds)", lambda c: " ".join(str(s) for _, s in c["gained"]) or "-")
    row("lost (seeds)", lambda c: " ".join(str(s) for _, s in c["lost"]) or "-")
    lines = ["| | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    lines += [f"| {name} | " + " | ".join(vals) + " |" for name, vals in rows]
    for side in ("base", "new"):
        if cmp["unpaired"][side]:
            listed = ", ".join(f"{h}/{s}" for h, s in cmp["unpaired"][side])
            lines.append(f"\nunpaired in --{side}: {listed}")
    return "\n".join(lines)


def main(argv: list[str] | None = None, prog: str = "covgs eval compare") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--base", nargs="+", required=True, help="covgs eval trials --json files")
    p.add_argument("--new", nargs="+", required=True, help="the same grasps, after a change")
    p.add_argument("--json", default=None, help="write the comparison here as well")
    ns = p.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        cmp = compare(load_side(ns.base), load_side(ns.new))
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    print(report(cmp))
    if ns.json:
        Path(ns.json).write_text(json.dumps(cmp, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
