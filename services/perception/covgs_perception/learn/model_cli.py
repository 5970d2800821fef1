"""``covgs model``: what a model file holds, and model files merged into one ensemble.

``covgs model info M [--json]`` prints the task, the members, the datasets it was trained on
(names and content hashes), the training settings that differ from today's defaults and the
final metrics. ``covgs model merge M1 M2 ... --out M`` writes the ensemble of models of one
task and architecture (trained with other seeds, or on other machines): what ``covgs eval
selection --model M1 M2`` evaluates, as one file for the perception service and ``covgs eval
trials``.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from covgs_perception.learn.model import TaskModel, ensemble, load_model


def _load(path: str, prog: str) -> TaskModel | None:
    try:
        return load_model(path)
    except FileNotFoundError:
        print(f"{prog}: no such model file: {path}", file=sys.stderr)
    except ValueError as e:  # not a model
        print(f"{prog}: {e}", file=sys.stderr)
    except (KeyError, TypeError) as e:  # a model file with a part missing or of another make
        print(f"{prog}: {path} is a damaged covgs model ({type(e).__name__}: {e})",
              file=sys.stderr)
    return None


def describe(model: TaskModel, path: str) -> dict[str, Any]:
    """The facts ``info`` prints, as JSON-ready data."""
    from covgs_perception.learn.train import TrainConfig

    info = model.info
    config = dict(info.get("config", {}))
    # as JSON holds them (a tuple default reads back as a list)
    defaults = json.loads(json.dumps(TrainConfig().to_dict()))
    changed = {k: v for k, v in config.items() if k in defaults and defaults[k] != v}
    return {"path": path, "model_id": info.get("model_id"), "created": info.get("created"),
            "task": model.task.name, "constraints": [c.kind for c in model.task.constraints],
            "members": model.n_members, "parts": info.get("members", []),
            "dataset_names": info.get("dataset_names", []),
            "datasets": info.get("datasets", []), "objects": info.get("objects", []),
            "config": config, "config_changed": changed,
            "metrics": {k: v for k, v in info.get("metrics", {}).items()
                        if not k.startswith("member")}}


def _print(d: dict[str, Any]) -> None:
    print(f"model {d['model_id']} ({d['path']}, created {d['created']})")
    print(f"  task        {d['task']}: {', '.join(d['constraints'])}")
    print(f"  members     {d['members']}" + (f" (from {', '.join(map(str, d['parts']))})"
                                             if d["parts"] else ""))
    names = ", ".join(d["dataset_names"]) or "-"
    print(f"  trained on  {names} (objects {', '.join(d['objects']) or '-'})")
    for h in d["datasets"]:
        print(f"              sha256 {h}")
    if d["config"]:
        changed = ", ".join(f"{k}={v}" for k, v in sorted(d["config_changed"].items()))
        print(f"  settings    {changed or 'the defaults of this version'}")
    if d["metrics"]:
        print("  final metrics" + (" (the first member's)" if d["members"] > 1 else ""))
    for k, v in sorted(d["metrics"].items()):
        print(f"  {k:40s} {v:.4f}" if isinstance(v, float) else f"  {k:40s} {v}")


def main(argv: list[str] | None = None, prog: str = "covgs model") -> int:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    info = sub.add_parser("info", help="what a model file holds")
    info.add_argument("model")
    info.add_argument("--json", action="store_true", help="print JSON")
    merge = sub.add_parser("merge", help="write the ensemble of model files")
    merge.add_argument("models", nargs="+")
    merge.add_argument("--out", required=True, help="the model file to write")
    a = ap.parse_args(argv)
    if a.cmd == "info":
        model = _load(a.model, prog)
        if model is None:
            return 2
        d = describe(model, a.model)
        if a.json:
            print(json.dumps(d, indent=2))
        else:
            _print(d)
        return 0
    if len(a.models) < 2:
        print(f"{prog} merge: give two or more model files", file=sys.stderr)
        return 2
    models = [_load(p, f"{prog} merge") for p in a.models]
    if any(m is None for m in models):
        return 2
    try:
        merged = ensemble([m for m in models if m is not None])
    except ValueError as e:
        print(f"{prog} merge: {e}", file=sys.stderr)
        return 2
    out = merged.save(a.out)
    print(f"wrote the ensemble of {merged.n_members} members ({len(models)} files) to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
