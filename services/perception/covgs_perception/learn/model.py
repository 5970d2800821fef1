"""The inference API: a trained task model that selects constraints on camera images.

::

    model = load_model("hammering.pt")
    blocks = model.select({"cam0": rgb0, "cam1": rgb1}, top_p=1)   # list[ConstraintBlock]

One block per camera per constraint, camera-major (cameras in sorted order, constraints in
task-file order), like :meth:`covgs_shared.task.TaskSpec.truth_blocks`. ``pixels`` are the
top-1 instance's features in graph-node order (lines listed down the image), ``error`` its psi,
``scores`` the top-p selection probabilities. A camera image with too few features for any
instance gives a block whose error and pixels are NaN and whose scores are empty.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from covgs_shared.messages import ConstraintBlock
from covgs_shared.task import ConstraintSpec, TaskSpec

from covgs_perception.learn import graphs
from covgs_perception.learn.features import FeatureExtractor, Features, desc_bits
from covgs_perception.learn.nn import PruneSizes, TaskFunction

FORMAT = "covgs-task-model/1"


@dataclass
class ModelConfig:
    """Architecture and run-time pruning of a task model (part of TrainConfig)."""

    hidden: int = 32
    z_dim: int = 16
    mp_steps: int = 2
    patch_size: int = 16
    use_desc: bool = True
    use_coords: bool = True
    run_keypoints: int = 200
    run_nodes: int = 24
    run_lines: int = 32
    min_line_length: float = 12.0
    grid: tuple[int, int] | None = None  # ORB quota per tile (columns, rows); None: global


@dataclass
class Selection:
    """The top-p instances of one constraint on one camera image.

    Shapes: inst (p, k) feature indices; pixels (p, k, 2); probs (p,); z (p, d);
    error (p, dim); n_candidates the number of instances scored.
    """

    constraint: ConstraintSpec
    camera: str
    inst: np.ndarray
    pixels: np.ndarray
    probs: np.ndarray
    z: np.ndarray
    error: np.ndarray
    n_candidates: int

    def block(self) -> ConstraintBlock:
        c = self.constraint
        k = graphs.structure(c.kind).n_nodes
        if len(self.inst) == 0:
            return ConstraintBlock(name=c.name, kind=c.kind, camera=self.camera,
                                   error=np.full(c.dim, np.nan), pixels=np.full((k, 2), np.nan),
                                   scores=np.zeros(0))
        return ConstraintBlock(name=c.name, kind=c.kind, camera=self.camera, error=self.error[0],
                               pixels=self.pixels[0], scores=self.probs)


def build_functions(task: TaskSpec, cfg: ModelConfig) -> torch.nn.ModuleList:
    return torch.nn.ModuleList([
        TaskFunction(c.kind, cfg.hidden, cfg.z_dim, cfg.mp_steps, cfg.use_desc, cfg.use_coords)
        for c in task.constraints
    ])


def feature_tensors(feats: Features) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (torch.from_numpy(feats.patches), torch.from_numpy(desc_bits(feats.desc)),
            torch.from_numpy(feats.coords()))


class TaskModel:
    """A task's functions T_k, one per constraint, with their feature extractor."""

    def __init__(self, task: TaskSpec, cfg: ModelConfig, functions: torch.nn.ModuleList,
                 info: dict[str, Any] | None = None) -> None:
        self.task = task
        self.cfg = cfg
        self.functions = functions.eval()
        self._fns: list[TaskFunction] = [cast(TaskFunction, f) for f in functions]
        self.info: dict[str, Any] = dict(info or {})
        self.extractor = FeatureExtractor(cfg.run_keypoints, cfg.patch_size,
                                          grid=tuple(cfg.grid) if cfg.grid else None)
        self.sizes = PruneSizes(nodes=cfg.run_nodes, lines=cfg.run_lines,
                                min_line_length=cfg.min_line_length)

    def features(self, image: np.ndarray) -> Features:
        return self.extractor(image)

    @torch.inference_mode()
    def select_features(self, feats: Features, camera: str = "", top_p: int = 1,
                        exhaustive: bool = False, sizes: PruneSizes | None = None
                        ) -> list[Selection]:
        """Selection on already extracted features: one :class:`Selection` per constraint."""
        patches, bits, coords = feature_tensors(feats)
        out = []
        for c, fn in zip(self.task.constraints, self._fns, strict=True):
            h0, ns = fn.node_inputs(patches, bits, coords)
            if exhaustive:
                cand = fn.exhaustive(h0, coords, ns, feats.xy, self.cfg.min_line_length)
            else:
                cand = fn.candidates(h0, coords, ns, feats.xy, sizes or self.sizes)
            b, z = fn.score(h0, coords, cand)
            if len(b) == 0:
                k, d = fn.struct.n_nodes, self.cfg.z_dim
                out.append(Selection(c, camera, np.zeros((0, k), np.int64),
                                     np.zeros((0, k, 2)), np.zeros(0), np.zeros((0, d)),
                                     np.zeros((0, c.dim)), 0))
                continue
            p = torch.softmax(b, dim=0)
            top = torch.topk(p, min(top_p, len(p))).indices.numpy()
            inst = cand.inst[top]
            px = graphs.orient_lines(feats.xy[inst], c.kind)
            out.append(Selection(c, camera, inst, px, p[top].numpy().astype(np.float64),
                                 z[top].numpy(), c.error(px), len(b)))
        return out

    def select_with_z(self, images: dict[str, np.ndarray], top_p: int = 1
                      ) -> list[Selection]:
        """Selections (with the top instances' embeddings z) per camera, camera-major."""
        out = []
        for cam in sorted(images):
            out += self.select_features(self.features(np.asarray(images[cam])), cam, top_p)
        return out

    def select(self, images: dict[str, np.ndarray], top_p: int = 1) -> list[ConstraintBlock]:
        """One :class:`ConstraintBlock` per camera per constraint (see the module doc)."""
        return [s.block() for s in self.select_with_z(images, top_p)]

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        constraints = [[c.form, c.tool, c.target] for c in self.task.constraints]
        blob = {"format": FORMAT, "task": self.task.name, "constraints": constraints,
                "model_config": vars(self.cfg),
                "state": self.functions.state_dict(), "info": self.info}
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(blob, tmp)
        tmp.replace(path)
        return path


def new_info(extra: dict[str, Any] | None = None) -> dict[str, Any]:
    return {"model_id": uuid.uuid4().hex[:12], "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **(extra or {})}


def load_model(path: str | Path) -> TaskModel:
    """A model file written by :func:`covgs_perception.learn.train.train`."""
    blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise ValueError(f"{path} is not a covgs task model ({FORMAT})")
    cfg = ModelConfig(**blob["model_config"])
    task = TaskSpec(str(blob["task"]), tuple(ConstraintSpec(*c) for c in blob["constraints"]))
    fns = build_functions(task, cfg)
    fns.load_state_dict(blob["state"])
    return TaskModel(task, cfg, fns, blob.get("info", {}))
