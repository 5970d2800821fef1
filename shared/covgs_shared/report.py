"""The run report of ``covgs demo``: Markdown and HTML from the evaluations' JSON files.

Inputs are the files the evaluation commands write: ``covgs eval selection --json`` (a list
``results`` of (method, hammer, constraint, acc, conacc, ...) records, and a Markdown report with
pictures beside it) and ``covgs eval trials --json`` (a list ``results`` of (method, hammer,
trials, success_rate, details) records).
"""

from __future__ import annotations

import html
import json
import math
import re
from pathlib import Path
from typing import Any

from covgs_shared.messages import KIND_ABBREV

#: the paper's Table III (success over 10 trials); F is a failure to run at all
PAPER_TABLE3 = {
    "behaviour cloning (paper)": {"A": "20%", "B": "20%", "C": "F", "D": "F"},
    "trajectory replay (paper)": {"A": "10%", "B": "10%", "C": "10%", "D": "10%"},
    "CoVGS-IL (paper)": {"A": "100%", "B": "90%", "C": "100%", "D": "70%"},
}
HAMMERS = ("A", "B", "C", "D")


def _load(path: Path | None) -> dict[str, Any] | None:
    if path is None or not Path(path).exists():
        return None
    return dict(json.loads(Path(path).read_text()))


def trials_table(trial_files: list[Path]) -> tuple[str, list[dict[str, Any]]]:
    records: list[dict[str, Any]] = []
    for f in trial_files:
        data = _load(f)
        if data:
            records += data.get("results", [])
    rows = ["| method | cameras | " + " | ".join(f"hammer {h}" for h in HAMMERS) + " |",
            "|---|---|" + "---|" * len(HAMMERS)]
    by_method: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for r in records:
        by_method.setdefault((str(r["method"]), str(r.get("cameras", ""))), {})[str(r["hammer"])] = r
    for (method, cams), per in by_method.items():
        cells = []
        for h in HAMMERS:
            rec = per.get(h)
            if rec is None:
                cells.append("")
            else:
                rate = 100 * float(rec["success_rate"])
                # records before the count existed have no "reached"
                reached = f", met {rec['reached']}" if "reached" in rec else ""
                cells.append(f"{rate:.0f}% ({rec.get('successes', '?')}/{rec['trials']}{reached})")
        rows.append(f"| {method} | {cams} | " + " | ".join(cells) + " |")
    for method, per_h in PAPER_TABLE3.items():
        rows.append(f"| *{method}* | 1 | " + " | ".join(per_h[h] for h in HAMMERS) + " |")
    return "\n".join(rows), records


def selection_during_trials(records: list[dict[str, Any]]) -> str:
    """Per method with an error source and hammer: the share of the trials' error frames whose
    selection was right in every camera, per constraint (``selection_right`` of
    ``covgs eval trials``); "" when no record has one."""
    per: dict[str, dict[str, dict[str, float]]] = {}
    for r in records:
        if r.get("selection_right"):
            per.setdefault(str(r["method"]), {})[str(r["hammer"])] = r["selection_right"]
    if not per:
        return ""
    rows = ["| method | " + " | ".join(f"hammer {h}" for h in HAMMERS) + " |",
            "|---|" + "---|" * len(HAMMERS)]
    for method, by_h in per.items():
        cells = [" / ".join(f"{KIND_ABBREV.get(kind, kind)} {100 * v:.0f}%"
                            for kind, v in sorted(by_h[h].items()))
                 if h in by_h else "" for h in HAMMERS]
        rows.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def error_curves(records: list[dict[str, Any]], out: Path) -> list[Path]:
    """One figure per method: the error norm over the steps of every trial, a panel per hammer."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    methods = sorted({str(r["method"]) for r in records})
    for method in methods:
        per = {str(r["hammer"]): r for r in records if r["method"] == method}
        series = {h: [d.get("error_norms") for d in r.get("details", []) if d.get("error_norms")]
                  for h, r in per.items()}
        if not any(series.values()):
            continue
        fig, axes = plt.subplots(1, len(HAMMERS), figsize=(3.2 * len(HAMMERS), 2.6), sharey=True)
        for ax, h in zip(axes, HAMMERS, strict=True):
            for s, d in zip(series.get(h, []), per.get(h, {}).get("details", []), strict=False):
                ax.plot(s, color="tab:green" if d.get("success") else "tab:red", lw=1)
            ax.set_title(f"hammer {h}")
            ax.set_xlabel("step")
            ax.set_yscale("log")
        axes[0].set_ylabel("||E|| (normalised)")
        fig.suptitle(f"{method}: error norm per trial (green: success)")
        fig.tight_layout()
        p = out / f"error_curves_{re.sub(r'[^A-Za-z0-9_.-]+', '_', method)}.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        paths.append(p)
    return paths


def labels_section(report: dict[str, Any]) -> list[str]:
    """Markdown lines of ``covgs eval labels``' JSON: what the demonstrations were found to agree
    on per camera, and the training labels per hammer, both against the sim's truth."""
    lines = ["## Training labels (against the sim's truth, which training never reads)", ""]
    goals = report.get("goals") or {}
    if goals:
        lines += ["The goal the demonstrations of each camera agree on; every line label lies "
                  "within 5 degrees of its axis, so an axis further off leaves them wrong.", "",
                  "| camera | goal point off the nail top | axis off the nail's axis |",
                  "|---|---|---|"]
        lines += [f"| {cam} | {g['point_off_px']:.1f} px | {g['direction_off_deg']:.1f} deg |"
                  for cam, g in goals.items()]
        lines.append("")
    hammers = report.get("hammers") or {}
    if hammers:
        kinds = [k for k in next(iter(hammers.values())) if k != "frames"]
        lines += ["Share of training frames with such a label, and the share of those labels "
                  "that are right.", "", "| hammer | frames | " + " | ".join(kinds) + " |",
                  "|---|---|" + "---|" * len(kinds)]
        for h, r in hammers.items():
            cells = [f"{100 * r[k]['frames']:.1f}%, {100 * r[k]['right']:.1f}% right"
                     if r[k]["frames"] else "none" for k in kinds]
            lines.append(f"| {h} | {r['frames']} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def write_report(out: Path, selection: Path | None, trials: list[Path], timing: list[tuple[str, float]],
                 job: Path | None = None, served_model: str = "", preset: str = "",
                 labels: Path | None = None) -> Path:
    out = Path(out)
    lines = [f"# covgs run report{f' ({preset} preset)' if preset else ''}", ""]
    table, records = trials_table(trials)
    limits = sorted({float(c["max_sim_time"]) for c in
                     ((_load(f) or {}).get("config", {}) for f in trials) if "max_sim_time" in c})
    limit = " or ".join(f"{t:g}" for t in limits) or "60"
    lines += ["## Robot trials (the paper's Table III)", "",
              "Success: the striking face's centre within the face's radius of the nail's top and the "
              f"head axis within 10 degrees of the nail's axis, within {limit} s of simulated time; "
              "random grasp per trial. \"met N\": N trials met that test at some frame on the way, "
              "ending there or not.", "", table, ""]
    during = selection_during_trials(records)
    if during:
        lines += ["Selection during the trials: the share of the error frames whose selection was "
                  "right in both cameras (the test of the selection tables, against the sim's truth).",
                  "", during, ""]
    for p in error_curves(records, out):
        lines += [f"![{p.stem}]({p.name})", ""]
    sel = _load(selection)
    if sel is not None and selection is not None:
        md = Path(selection).with_suffix(".md")
        lines += ["## Selection on the robot's random-motion videos (Tables I and II)", ""]
        if md.exists():
            body = md.read_text().split("\n", 1)[1] if md.read_text().startswith("#") else md.read_text()
            lines += [body.strip(), ""]
    job_info = _load(job)
    if job_info:
        lines += ["## Training", "", f"- job `{job_info.get('job_id')}`: {job_info.get('status')} "
                  f"{job_info.get('message', '')}".rstrip(),
                  f"- model served by perception: `{served_model or 'none'}`", ""]
        metrics = job_info.get("result") or job_info.get("metrics") or {}
        if isinstance(metrics, dict) and metrics:
            lines += ["| metric | value |", "|---|---|"]
            lines += [f"| {k} | {_fmt(v)} |" for k, v in sorted(metrics.items())
                      if not isinstance(v, dict | list)]
            lines.append("")
    label_report = _load(labels)
    if label_report:
        lines += labels_section(label_report)
    lines += ["## Timing", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {name} | {sec:.1f} |" for name, sec in timing]
    md_path = out / "report.md"
    md_path.write_text("\n".join(lines) + "\n")
    (out / "report.html").write_text(markdown_to_html("\n".join(lines), title="covgs run report"))
    return md_path


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    return str(v)


def markdown_to_html(md: str, title: str = "") -> str:
    """The subset of Markdown the reports use: headings, tables, images, lists, paragraphs."""
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
           "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}"
           "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:3px 8px}"
           "img{max-width:100%}</style></head><body>"]
    lines = md.splitlines()
    i = 0

    def inline(text: str) -> str:
        t = html.escape(text)
        t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
        t = re.sub(r"\*([^*]+)\*", r"<em>\1</em>", t)
        return t

    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{level}>{inline(line[level:].strip())}</h{level}>")
        elif line.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            out.append("<table>")
            for k, cells in enumerate(rows):
                if k == 1 and all(set(c) <= set("-:") for c in cells):
                    continue
                tag = "th" if k == 0 else "td"
                out.append("<tr>" + "".join(f"<{tag}>{inline(c)}</{tag}>" for c in cells) + "</tr>")
            out.append("</table>")
            continue
        elif m := re.match(r"!\[([^\]]*)\]\(([^)]+)\)", line):
            out.append(f"<p><img alt='{html.escape(m.group(1))}' src='{html.escape(m.group(2))}'></p>")
        elif line.startswith("- "):
            out.append("<ul>")
            while i < len(lines) and lines[i].startswith("- "):
                out.append(f"<li>{inline(lines[i][2:])}</li>")
                i += 1
            out.append("</ul>")
            continue
        elif line.strip():
            out.append(f"<p>{inline(line)}</p>")
        i += 1
    out.append("</body></html>")
    return "\n".join(out)
