"""The learnable parts of a task function T_k = (E_k, U_k), plus the part scorers for pruning.

Pipeline for one image with N features and one constraint kind k::

    h0_i   = NodeEncoder(patch_i, orb_i, y_i)                      (N, H)
    s_i^r  = node score of feature i in role r (tool, target)      (N, 2)
    s_l^r  = line score of a line l = {a, b} in role r             (L,)
    z      = E_k(instance)  (GRU message passing, group readout)   (K, d)
    b      = U_k(z) + sum of the instance's part scores            (K,)
    w      = softmax(b) over the frame's instances                 (K,)

The part scores are a summand of b, so the gradient that trains b also trains them to rank the
parts that take part in good instances; at run time they prune (top-M nodes per role, then
top-L lines per role) before the graph encoder runs on the few remaining instances.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from covgs_perception.learn import graphs, stacked
from covgs_perception.learn.graphs import GraphStructure


def _patch_cnn() -> nn.Sequential:
    """(N, 3, P, P) -> (N, 32, P / 4, P / 4)."""
    return nn.Sequential(
        nn.Conv2d(3, 16, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(32, 32, 3, stride=1, padding=1), nn.ReLU(),
    )


def _channels_last(patches: torch.Tensor, pool: int = 1) -> torch.Tensor:
    """(N, P, P, C) uint8 -> (N, C, P / pool, P / pool) float in [-0.5, 0.5], each output pixel
    the mean of a ``pool x pool`` square, stored channels-last: the CPU convolutions run
    1.2-1.7x faster on that layout than on a strided slice or NCHW. The squares are summed
    as ``pool^2`` strided slices: torch's pooling layers, and a mean over the dimensions of
    a reshape, take 5-15x longer on this layout."""
    x = patches.float()
    if pool > 1:
        n, h, w, c = x.shape
        squares = [x[:, i:h - h % pool:pool, j:w - w % pool:pool]
                   for i in range(pool) for j in range(pool)]
        x = squares[0]
        for sq in squares[1:]:
            x = x + sq
        x = x / float(pool * pool)
    return x.contiguous().permute(0, 3, 1, 2) / 255.0 - 0.5


@dataclass(frozen=True)
class PatchImages:
    """A frame's keypoint patches as the node encoders' CNNs read them (:func:`_channels_last`).

    Every node encoder of a model reads the same patches: a model converts them once and
    hands this to each constraint's encoder and each ensemble member (the conversion cost
    as much as a member's CNN).

    Shapes:
        patch (N, 3, P, P), context (N, 3, P / pool, P / pool) or None, float channels-last
    """

    patch: torch.Tensor
    context: torch.Tensor | None
    context_pool: int


class NodeEncoder(nn.Module):
    """Node inputs from the feature's patch, ORB descriptor, coordinates and motion.

    .. math::
        h^0_i = \\mathrm{MLP}\\big([\\,\\mathrm{CNN}(P_i);\\; \\mathrm{CNN}_c(C_i);\\;
        W_d\\, x^{orb}_i;\\; y_i;\\; m_i\\,]\\big)

    with ``P_i`` the RGB patch (scaled to [-0.5, 0.5]), ``C_i`` the context patch (with
    ``context``: the square a few times wider around the keypoint at lower resolution,
    :func:`covgs_perception.learn.features.extract_context`), ``x^orb`` the 256 descriptor
    bits in {-1, 1}, ``y_i`` the coordinates normalised to [-1, 1] and ``m_i`` how fast the
    feature moves (:func:`covgs_perception.learn.features.motion_feature`, with
    ``use_motion``). Both CNNs are pooled by mean and max over their maps. ``context_pool``
    averages the context patch over that many pixels square first: its job is the coarse
    layout around the feature, and the CNN's cost falls with the square of it.

    Shapes:
        patches (N, P, P, 3) uint8 ((N, P, P, 6) with ``context``: the patch, then the context
        patch) or their :class:`PatchImages`, bits (N, 256), coords (N, 2), motion (N,)
        -> (N, H)
    """

    def __init__(self, hidden: int, use_desc: bool = True, use_coords: bool = True,
                 use_motion: bool = False, context: bool = False, context_pool: int = 1) -> None:
        super().__init__()
        self.use_desc, self.use_coords, self.use_motion = use_desc, use_coords, use_motion
        self.cnn = _patch_cnn()
        self.context_pool = int(context_pool)
        self.context_cnn = _patch_cnn() if context else None
        self.desc = nn.Linear(256, 32) if use_desc else None
        width = (64 * (2 if context else 1) + (32 if use_desc else 0) + (2 if use_coords else 0)
                 + int(use_motion))
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(), nn.Linear(hidden, hidden))

    def prepare(self, patches: torch.Tensor | PatchImages) -> PatchImages:
        """The uint8 patches as this encoder's CNNs read them; a :class:`PatchImages` is
        checked and passed on."""
        if isinstance(patches, PatchImages):
            if (patches.context is None) != (self.context_cnn is None) or (
                    patches.context is not None and patches.context_pool != self.context_pool):
                raise ValueError(f"these patch images were prepared for another node encoder "
                                 f"(context {patches.context is not None}, pool "
                                 f"{patches.context_pool}; this one: context "
                                 f"{self.context_cnn is not None}, pool {self.context_pool})")
            return patches
        channels = 6 if self.context_cnn is not None else 3
        if patches.shape[-1] != channels:
            raise ValueError(f"this node encoder wants patches with {channels} channels, got "
                             f"{tuple(patches.shape)} (a model with a context patch needs "
                             "features extracted with one, and the other way round)")
        context = (None if self.context_cnn is None
                   else _channels_last(patches[..., 3:], self.context_pool))
        return PatchImages(_channels_last(patches[..., :3]), context, self.context_pool)

    def cnn_features(self, images: PatchImages) -> torch.Tensor:
        """The CNNs' maps pooled by mean and max: (N, 64), (N, 128) with ``context``."""
        f = self.cnn(images.patch)
        # mean keeps the patch's overall colour, max its strongest local structure
        parts = [f.mean(dim=(2, 3)), f.amax(dim=(2, 3))]
        if self.context_cnn is not None:
            assert images.context is not None
            g = self.context_cnn(images.context)
            parts += [g.mean(dim=(2, 3)), g.amax(dim=(2, 3))]
        return torch.cat(parts, dim=-1)

    def forward(self, patches: torch.Tensor | PatchImages, bits: torch.Tensor,
                coords: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        images = self.prepare(patches)
        parts = [self.cnn_features(images)]
        if self.desc is not None:
            parts.append(self.desc(bits))
        if self.use_coords:
            parts.append(coords)
        if self.use_motion:
            parts.append((torch.zeros(len(coords)) if motion is None else motion)[:, None])
        return self.mlp(torch.cat(parts, dim=-1))


class MessagePassing(nn.Module):
    """One GRU message-passing step on a batch of instances of one fixed structure.

    .. math::
        m_{v \\to w} = \\mathrm{MLP}([h_v; h_w; a_{vw}; \\mathbb{1}_{type(vw)}]), \\qquad
        h'_w = \\mathrm{GRU}\\Big(\\tfrac{1}{|\\mathcal{N}(w)|}\\sum_{v \\to w} m_{v \\to w},\\; h_w\\Big)

    ``a_vw = (y_w - y_v, |y_w - y_v|)`` in normalised coordinates: the geometry of the edge.
    Relabelling interchangeable nodes permutes edges onto edges of the same type with the
    attributes recomputed for the new endpoints, so the step is permutation-equivariant.

    Shapes:
        h (B, k, H), edge_attr (B, E, 3) -> (B, k, H)
    """

    src: torch.Tensor
    dst: torch.Tensor
    etype: torch.Tensor
    agg: torch.Tensor

    def __init__(self, struct: GraphStructure, hidden: int) -> None:
        super().__init__()
        e = torch.as_tensor(struct.edges)
        self.register_buffer("src", e[:, 0].clone(), persistent=False)
        self.register_buffer("dst", e[:, 1].clone(), persistent=False)
        onehot = torch.nn.functional.one_hot(e[:, 2], 2).float()
        self.register_buffer("etype", onehot, persistent=False)
        agg = torch.zeros(struct.n_nodes, len(e))
        agg[e[:, 1], torch.arange(len(e))] = 1.0
        agg = agg / agg.sum(1, keepdim=True).clamp(min=1.0)
        self.register_buffer("agg", agg, persistent=False)  # (k, E) mean over incoming edges
        self.msg = nn.Sequential(nn.Linear(2 * hidden + 3 + 2, hidden), nn.ReLU(),
                                 nn.Linear(hidden, hidden))
        self.gru = nn.GRUCell(hidden, hidden)

    def message(self, h_src: torch.Tensor, h_dst: torch.Tensor, edge_attr: torch.Tensor
                ) -> torch.Tensor:
        etype = self.etype.expand(h_src.shape[0], -1, -1)
        return self.msg(torch.cat([h_src, h_dst, edge_attr, etype], dim=-1))

    def aggregate(self, m: torch.Tensor) -> torch.Tensor:
        return torch.einsum("ke,beh->bkh", self.agg, m)

    def update(self, h: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        b, k, hid = h.shape
        return self.gru(a.reshape(b * k, hid), h.reshape(b * k, hid)).reshape(b, k, hid)

    def forward(self, h: torch.Tensor, edge_attr: torch.Tensor) -> torch.Tensor:
        m = self.message(h[:, self.src], h[:, self.dst], edge_attr)
        return self.update(h, self.aggregate(m))


def edge_attributes(struct: GraphStructure, coords: torch.Tensor) -> torch.Tensor:
    """``(dy, |dy|)`` per directed edge. coords (B, k, 2) -> (B, E, 3)."""
    e = torch.as_tensor(struct.edges)
    d = coords[:, e[:, 1]] - coords[:, e[:, 0]]
    return torch.cat([d, d.norm(dim=-1, keepdim=True)], dim=-1)


class GraphEncoder(nn.Module):
    """E_k: T shared-weight GRU message-passing steps, then a readout invariant to reordering
    the interchangeable nodes of each primitive.

    .. math::
        h^0_w \\leftarrow h^0_w + \\rho_{role(w)}, \\quad h^{t+1} = \\mathrm{MP}(h^t), \\quad
        z = \\mathrm{MLP}\\big([\\,\\mathrm{mean}_{g_1} h^T; \\max_{g_1} h^T;
        \\mathrm{mean}_{g_2} h^T; \\max_{g_2} h^T\\,]\\big)

    with ``g_1`` the tool group and ``g_2`` the target group (tool and target are *not*
    interchangeable, so they are concatenated in that order; within a group mean and max are
    symmetric functions).

    Shapes:
        h0 (B, k, H), coords (B, k, 2) -> z (B, d)
    """

    roles: torch.Tensor

    def __init__(self, struct: GraphStructure, hidden: int, z_dim: int, steps: int) -> None:
        super().__init__()
        self.struct = struct
        self.z_dim = z_dim
        self.steps = steps
        self.role = nn.Embedding(2, hidden)
        self.register_buffer("roles", torch.as_tensor(struct.roles), persistent=False)
        self.mp = MessagePassing(struct, hidden)
        self.readout = nn.Sequential(nn.Linear(4 * hidden, hidden), nn.ReLU(),
                                     nn.Linear(hidden, z_dim))

    def forward(self, h0: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        h = h0 + self.role(self.roles)[None]
        ea = edge_attributes(self.struct, coords)
        for _ in range(self.steps):
            h = self.mp(h, ea)
        pooled = []
        for g in self.struct.groups:
            hg = h[:, list(g)]
            pooled += [hg.mean(dim=1), hg.amax(dim=1)]
        return self.readout(torch.cat(pooled, dim=-1))


class Selector(nn.Module):
    """U_k: the task relevance score of an instance, ``b = MLP(z)``. z (B, d) -> (B,)."""

    def __init__(self, z_dim: int, hidden: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(z_dim, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.mlp(z).squeeze(-1)


#: the line image's samples: positions along a line, and the offsets across it (line pixels)
STRIP_SAMPLES = 8
STRIP_OFFSET = 1.5  # line-image pixels (3 px of a 640 x 480 view) to each side of the line


def sample_strips(image: torch.Tensor, coords: torch.Tensor, lines: torch.Tensor,
                  samples: int = STRIP_SAMPLES, offset: float = STRIP_OFFSET) -> torch.Tensor:
    """The image along each line and beside it, bilinearly sampled.

    Sample ``s`` of line (a, b) lies at ``y_a + (s + 1/2) / S (y_b - y_a)``, and beside it at
    ``offset`` pixels along the normal ``n = (-dy_v, dy_u) / |dy|`` (0: one side, 2: the other).
    Listing the line as (b, a) reverses the samples and swaps the sides.

    Convention: ``coords`` normalised to [-1, 1] over the full image, -1 and 1 the centres of
    the line image's first and last pixels (``align_corners=True``).

    Shapes:
        image (3, H, W) float, coords (N, 2), lines (L, 2) -> (L, S, 3 sides, 3 channels)
    """
    h, w = image.shape[1:]
    half = coords.new_tensor([(w - 1) / 2.0, (h - 1) / 2.0])
    pa = (coords[lines[:, 0]] + 1.0) * half  # (L, 2) line-image pixels
    pb = (coords[lines[:, 1]] + 1.0) * half
    d = pb - pa
    normal = torch.stack([-d[:, 1], d[:, 0]], dim=-1) / d.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    t = (torch.arange(samples, dtype=coords.dtype) + 0.5) / samples
    centres = pa[:, None] + t[None, :, None] * d[:, None]  # (L, S, 2)
    sides = coords.new_tensor([-offset, 0.0, offset])
    pts = centres[:, :, None] + sides[None, None, :, None] * normal[:, None, None]  # (L,S,3,2)
    grid = (pts / half - 1.0).reshape(1, len(lines), samples * 3, 2)
    out = nn.functional.grid_sample(image[None], grid, mode="bilinear", padding_mode="border",
                                    align_corners=True)  # (1, 3, L, S * 3)
    return out[0].permute(1, 2, 0).reshape(len(lines), samples, 3, 3)


@dataclass(frozen=True)
class StripFeatures:
    """What lies along each line, before any learned weight (:func:`strip_features`).

    Shapes:
        samples (L, S, 9): per sample the colour on the line, ``|l - r|`` and
        ``(l + r) / 2 - c``; spread (L, 3): the colour's standard deviation along the line
    """

    samples: torch.Tensor
    spread: torch.Tensor


def strip_features(image: torch.Tensor, coords: torch.Tensor, lines: torch.Tensor
                   ) -> StripFeatures:
    """The line scorer's pixel inputs from :func:`sample_strips`. They hold no weight, so
    the members of an ensemble share them (sampling and the spread cost more than a
    member's strip MLP). Each is unchanged by listing a line the other way round.

    Shapes:
        image (3, H, W), coords (N, 2), lines (L, 2) -> :class:`StripFeatures`
    """
    st = sample_strips(image, coords, lines)
    left, on, right = st[:, :, 0], st[:, :, 1], st[:, :, 2]
    # the centred sum of squares: torch.std takes 4x longer over this short middle dimension
    dev = on - on.mean(dim=1, keepdim=True)
    return StripFeatures(torch.cat([on, (left - right).abs(), (left + right) / 2 - on], -1),
                         (dev * dev).mean(dim=1).sqrt())


class LineScorer(nn.Module):
    """Score of a line primitive {a, b} in each role, symmetric in a and b.

    .. math::
        s^r_{ab} = s^r_a + s^r_b + \\mathrm{MLP}_r([h_a + h_b; h_a \\odot h_b; |dy|;
        \\cos 2\\theta; \\sin 2\\theta; \\,p_{ab}])

    (the doubled angle of the direction ``dy`` is the same for both listings of the line).
    With ``line_pixels``, ``p_ab`` is what lies along the line: per sample of
    :func:`sample_strips` the colour on the line ``c``, the contrast across it ``|l - r|``
    and ``(l + r) / 2 - c``, encoded by a small MLP and pooled by mean and max over the
    samples, with the colour's spread along the line. Every term is unchanged by listing the
    line the other way round. (The endpoints' patches alone cannot tell a line along the
    hammer's head from one across it into the background: both start on the same corners.)

    Shapes:
        h0 (N, H), coords (N, 2), node_scores (N, 2), lines (L, 2), image (3, H', W') or None
        -> (L, 2)
    """

    def __init__(self, hidden: int, line_pixels: bool = False) -> None:
        super().__init__()
        self.strip = (nn.Sequential(nn.Linear(9, 16), nn.ReLU(), nn.Linear(16, 16), nn.ReLU())
                      if line_pixels else None)
        width = 2 * hidden + 3 + (2 * 16 + 3 if line_pixels else 0)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.ReLU(), nn.Linear(hidden, 2))

    def forward(self, h0: torch.Tensor, coords: torch.Tensor, node_scores: torch.Tensor,
                lines: torch.Tensor, image: torch.Tensor | None = None,
                strips: StripFeatures | None = None) -> torch.Tensor:
        """``strips``: :func:`strip_features` of these lines when already computed (else
        from ``image``)."""
        ha, hb = h0[lines[:, 0]], h0[lines[:, 1]]
        d = coords[lines[:, 1]] - coords[lines[:, 0]]
        length = d.norm(dim=-1, keepdim=True)
        ang = torch.atan2(d[:, 1:], d[:, :1])
        parts = [ha + hb, ha * hb, length, torch.cos(2 * ang), torch.sin(2 * ang)]
        if self.strip is not None:
            if strips is None:
                if image is None:
                    raise ValueError("this line scorer reads the line image (line_pixels): "
                                     "pass the frame's image")
                strips = strip_features(image, coords, lines)
            f = self.strip(strips.samples)
            parts += [f.mean(dim=1), f.amax(dim=1), strips.spread]
        pair = self.mlp(torch.cat(parts, dim=-1))
        return node_scores[lines[:, 0]] + node_scores[lines[:, 1]] + pair


@dataclass
class Candidates:
    """The instances built for one image and what their part scores are.

    Attributes:
        inst: (K, k) feature indices in node order.
        part: (K,) the sum of the instance's part scores (a tensor, differentiable).
    """

    inst: np.ndarray
    part: torch.Tensor


@dataclass
class PruneSizes:
    """How many parts survive each pruning level (per role)."""

    nodes: int = 24  # top-M nodes per role
    lines: int = 32  # top-L lines per role (line kinds only)
    min_line_length: float = 12.0  # pixels
    tool_min_line_length: float = 0.0  # pixels, the tool role's lines (0: min_line_length)
    explore_nodes: int = 0  # training: random extra nodes per role
    explore_lines: int = 0  # training: random extra lines per role
    line_nodes: int | None = None  # top-M nodes per line role (None: ``nodes``)
    instances: int | None = None  # top-K instances by their part scores (None: every pairing)


class TaskFunction(nn.Module):
    """T_k = (E_k, U_k) for one constraint, with its node encoder and part scorers.

    Shapes (one image):
        patches (N, P, P, 3) uint8 ((N, P, P, 6) with ``context``), bits (N, 256), coords
        (N, 2) normalised, xy (N, 2) pixels, motion (N,)
    """

    def __init__(self, kind: str, hidden: int = 32, z_dim: int = 16, steps: int = 2,
                 use_desc: bool = True, use_coords: bool = True, use_motion: bool = False,
                 line_pixels: bool = False, context: bool = False, context_pool: int = 1) -> None:
        super().__init__()
        self.kind = kind
        self.struct = graphs.structure(kind)
        self.nodes = NodeEncoder(hidden, use_desc, use_coords, use_motion, context, context_pool)
        self.node_head = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 2))
        has_lines = any(len(g) == 2 for g in self.struct.groups)
        self.line_head: nn.Module | None = (LineScorer(hidden, line_pixels) if has_lines
                                                  else None)
        self.encoder = GraphEncoder(self.struct, hidden, z_dim, steps)
        self.selector = Selector(z_dim, hidden)

    def prepare_patches(self, patches: torch.Tensor | PatchImages) -> PatchImages:
        """The patches as the node encoder reads them (:meth:`NodeEncoder.prepare`): a
        model with several constraints converts a frame's patches once."""
        return self.nodes.prepare(patches)

    def node_inputs(self, patches: torch.Tensor | PatchImages, bits: torch.Tensor,
                    coords: torch.Tensor, motion: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> h0 (N, H), node scores (N, 2) (tool role, target role)."""
        h0 = self.nodes(patches, bits, coords, motion)
        return h0, self.node_head(h0)

    def candidates(self, h0: torch.Tensor, coords: torch.Tensor, node_scores: torch.Tensor,
                   xy: np.ndarray, sizes: PruneSizes, rng: np.random.Generator | None = None,
                   keep: np.ndarray | None = None, image: torch.Tensor | None = None
                   ) -> Candidates:
        """Pruned instances: the top nodes of each role, then the top lines among them.

        ``keep`` (k,), an instance whose parts join their roles' pools whatever they score
        (the followed choice: its target then pairs with every tool part, and the other way).
        With ``sizes.nodes`` (and ``line_nodes``) ``>= N``, ``sizes.lines`` at least the
        number of lines and ``sizes.instances`` ``None`` this equals the exhaustive enumeration
        (same instances, same order of roles). ``sizes.instances`` keeps the pairings of the
        best part-score sums only, and every pairing of ``keep``'s parts: the graph encoder's
        cost is per instance.
        """
        n = h0.shape[0]
        s = node_scores.detach().cpu().numpy()
        per_role: list[tuple[np.ndarray, torch.Tensor]] = []
        for r, g in enumerate(self.struct.groups):
            own = None if keep is None else np.sort(np.asarray(keep)[list(g)]).astype(np.int64)
            m = sizes.nodes if len(g) == 1 or sizes.line_nodes is None else sizes.line_nodes
            top = _top(s[:, r], m)
            if rng is not None and sizes.explore_nodes > 0:
                top = np.union1d(top, rng.choice(n, min(n, sizes.explore_nodes), replace=False))
            if own is not None:
                top = np.union1d(top, own)
            if len(g) == 1:
                per_role.append((np.sort(top)[:, None], node_scores[np.sort(top), r]))
                continue
            assert self.line_head is not None
            lines = graphs.lines_among(top, xy, sizes.min_line_length if r else
                                       max(sizes.min_line_length, sizes.tool_min_line_length))
            if own is not None and not (lines == own).all(axis=1).any():
                lines = np.concatenate([lines.reshape(-1, 2), own[None]])  # shorter now
            if len(lines) == 0:
                per_role.append((lines, node_scores.new_zeros(0)))
                continue
            ls = self.line_head(h0, coords, node_scores, torch.as_tensor(lines), image)[:, r]
            chosen = _top(ls.detach().cpu().numpy(), sizes.lines)
            if rng is not None and sizes.explore_lines > 0:
                chosen = np.union1d(chosen, rng.choice(len(lines), min(len(lines),
                                                                       sizes.explore_lines),
                                                       replace=False))
            if own is not None:
                chosen = np.union1d(chosen, np.nonzero((lines == own).all(axis=1))[0])
            chosen = np.sort(chosen)
            per_role.append((lines[chosen], ls[chosen]))
        (pa, sa), (pb, sb) = per_role
        inst, pair = combine_parts(pa, pb)
        part = sa[torch.as_tensor(pair[:, 0])] + sb[torch.as_tensor(pair[:, 1])]
        if sizes.instances is not None and len(inst) > sizes.instances:
            chosen = _top(part.detach().cpu().numpy(), sizes.instances)
            if keep is not None:  # the held parts keep every pairing (the followed choice)
                held = np.asarray(keep, np.int64).copy()
                for g in self.struct.groups:  # as the pruning lists lines: in index order
                    held[list(g)] = np.sort(held[list(g)])
                shares = graphs.shared_roles(inst, held, self.struct.groups).any(axis=1)
                chosen = np.union1d(chosen, np.nonzero(shares)[0])
            inst, part = inst[chosen], part[torch.as_tensor(chosen)]
        return Candidates(inst, part)

    def exhaustive(self, h0: torch.Tensor, coords: torch.Tensor, node_scores: torch.Tensor,
                   xy: np.ndarray, min_line_length: float, image: torch.Tensor | None = None,
                   tool_min_line_length: float = 0.0) -> Candidates:
        """Every instance of the frame (N^2, N^3 or N^4 of them), scored part by part without
        any pruning: the reference the pruned path is tested against (small N only)."""
        inst = graphs.exhaustive_instances(self.kind, h0.shape[0], xy, min_line_length,
                                           tool_min_line_length)
        return Candidates(inst, self.part_scores(h0, coords, node_scores, inst, image))

    def part_scores(self, h0: torch.Tensor, coords: torch.Tensor, node_scores: torch.Tensor,
                    inst: np.ndarray, image: torch.Tensor | None = None) -> torch.Tensor:
        """The sum of the part scores of given instances (K, k) -> (K,)."""
        part = node_scores.new_zeros(len(inst))
        for r, g in enumerate(self.struct.groups):
            if len(g) == 1:
                part = part + node_scores[torch.as_tensor(inst[:, g[0]]), r]
            else:
                assert self.line_head is not None
                lines = np.sort(inst[:, list(g)], axis=1)
                part = part + self.line_head(h0, coords, node_scores, torch.as_tensor(lines),
                                             image)[:, r]
        return part

    def with_instances(self, h0: torch.Tensor, coords: torch.Tensor, node_scores: torch.Tensor,
                       cand: Candidates, extra: np.ndarray, image: torch.Tensor | None = None
                       ) -> Candidates:
        """The candidates plus those of ``extra`` (K, k) they do not hold yet, part-scored.
        (A line's endpoints in index order, as the pruning lists them.)"""
        if not len(extra):
            return cand
        allinst = np.concatenate([cand.inst, extra])
        _, first = np.unique(allinst, axis=0, return_index=True)
        new = np.sort(first[first >= len(cand.inst)]) - len(cand.inst)
        if not len(new):
            return cand
        return Candidates(np.concatenate([cand.inst, extra[new]]), torch.cat(
            [cand.part, self.part_scores(h0, coords, node_scores, extra[new], image)]))

    def score(self, h0: torch.Tensor, coords: torch.Tensor, cand: Candidates
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> relevance b (K,) and embeddings z (K, d) of the candidate instances."""
        if len(cand.inst) == 0:
            return h0.new_zeros(0), h0.new_zeros(0, self.encoder.z_dim)
        idx = torch.as_tensor(cand.inst)
        z = self.encoder(h0[idx], coords[idx])
        return self.selector(z) + cand.part, z


def _top(scores: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest scores (all when k >= len); ties broken by index."""
    if k >= len(scores):
        return np.arange(len(scores))
    return np.sort(np.argpartition(-scores, k - 1)[:k]).astype(np.int64)


def combine_parts(pa: np.ndarray, pb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tool parts x target parts sharing no feature -> (K, k) instances, (K, 2) part indices."""
    ga, gb = np.meshgrid(np.arange(len(pa)), np.arange(len(pb)), indexing="ij")
    ia, ib = ga.reshape(-1), gb.reshape(-1)
    a, b = pa[ia], pb[ib]
    keep = np.ones(len(ia), bool)
    for i in range(a.shape[1]):
        for j in range(b.shape[1]):
            keep &= a[:, i] != b[:, j]
    return np.concatenate([a, b], axis=1)[keep].astype(np.int64), np.stack([ia, ib], -1)[keep]


class _Stacks:
    """Members' layers stacked for inference (:mod:`covgs_perception.learn.stacked`), built
    on first use with autograd off and again when a member's parameter has changed in place
    (an optimiser step, ``load_state_dict``) or the owner is a copy."""

    def __init__(self, build: Callable[[Any], Any]) -> None:
        self._build = build  # owner -> stacks; a module's function, so that copies pickle
        self._params: list[torch.Tensor] = []
        self._key: list[int] | None = None
        self._built: Any = None

    def get(self, owner: nn.Module) -> Any:
        """The stacks of ``owner``'s members; None while autograd is on (training goes
        through the members)."""
        if torch.is_grad_enabled():
            return None
        # walking the modules for their parameters cost 0.5 ms a call: the list is kept
        if self._key is None or not self._params or self._params[0] is not next(
                owner.parameters()):
            self._params, self._key = list(owner.parameters()), None
        key = [p._version for p in self._params]
        if key != self._key:
            # ordinary tensors even when asked inside inference mode: the stacks outlive it
            with torch.inference_mode(False), torch.no_grad():
                self._built = self._build(owner)
            self._key = key
        return self._built


class _MeanLineHead(nn.Module):
    """The members' line scores, averaged; h0 is the members' node inputs side by side."""

    def __init__(self, heads: list[nn.Module], hidden: int) -> None:
        super().__init__()
        self.heads = nn.ModuleList(heads)
        self.hidden = hidden

    def forward(self, h0: torch.Tensor, coords: torch.Tensor, node_scores: torch.Tensor,
                lines: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        hs = h0.split(self.hidden, dim=-1)
        # the members' line heads run one by one: with the members stacked they ran slower
        # (their products are large, and moving a shared input's product to the members'
        # layout cost more than it saved; stacked's note)
        strips = (strip_features(image, coords, lines)
                  if image is not None and any(getattr(hd, "strip", None) is not None
                                               for hd in self.heads) else None)
        return torch.stack([head(h, coords, node_scores, lines, image, strips)
                            for head, h in zip(self.heads, hs, strict=True)]).mean(0)


def _drop_aliased_keys(module: nn.Module, state_dict: dict[str, Any], prefix: str,
                       *_: Any) -> None:
    """Model files written before session 13 list the aliases' tensors (below) under the
    ensemble's ``encoder.`` and ``line_head.`` as well. They are the members' own tensors under
    a second name, which load with the members, so those keys are dropped."""
    for key in [k for k in state_dict
                if k.startswith((prefix + "encoder.", prefix + "line_head."))]:
        del state_dict[key]


class EnsembleFunction(TaskFunction):
    """T_k as the mean of M independently trained task functions of the same kind.

    .. math::
        s_i = \\tfrac{1}{M} \\sum_m s^{(m)}_i, \\qquad
        b = \\tfrac{1}{M} \\sum_m \\big(U^{(m)}(E^{(m)}(\\cdot)) + \\text{parts}^{(m)}\\big)

    Node and line scores, and so the pruning, are the members' averages (a line's score is
    linear in its nodes' scores, so averaging the node scores first gives the same). Runs of
    one configuration differ much from seed to seed; their mean ranks more steadily. ``z`` is
    the first member's.

    Shapes: as :class:`TaskFunction`; the node inputs ``h0`` it hands around are the members'
    side by side, (N, M * H).
    """

    _stacks: _Stacks

    def __init__(self, members: list[TaskFunction]) -> None:
        nn.Module.__init__(self)
        if not members or len({m.kind for m in members}) != 1:
            raise ValueError("an ensemble needs members of one constraint kind")
        self.kind = members[0].kind
        self.struct = members[0].struct
        self.members = nn.ModuleList(members)
        self.hidden = members[0].encoder.role.embedding_dim
        heads = [m.line_head for m in members]
        # The mean head and the encoder alias modules the members own. Set as modules they
        # would be registered a second time: a state dict listed their tensors under a second
        # name (42 of the default model's 214 entries; stored once, as they share storage).
        object.__setattr__(self, "line_head", None if heads[0] is None
                           else _MeanLineHead([h for h in heads if h is not None], self.hidden))
        object.__setattr__(self, "encoder", members[0].encoder)  # for z_dim
        object.__setattr__(self, "_stacks", _Stacks(_ensemble_stacks))
        self.register_load_state_dict_pre_hook(_drop_aliased_keys)

    def member_functions(self) -> list[TaskFunction]:
        return [m for m in self.members if isinstance(m, TaskFunction)]

    def prepare_patches(self, patches: torch.Tensor | PatchImages) -> PatchImages:
        return self.member_functions()[0].prepare_patches(patches)  # one architecture

    def node_inputs(self, patches: torch.Tensor | PatchImages, bits: torch.Tensor,
                    coords: torch.Tensor, motion: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        images = self.prepare_patches(patches)  # once for all members
        fused = self._stacks.get(self)
        if fused is None:
            outs = [m.node_inputs(images, bits, coords, motion) for m in self.member_functions()]
            return (torch.cat([h for h, _ in outs], dim=-1),
                    torch.stack([s for _, s in outs]).mean(0))
        # the convolutions: per member (stacked's note)
        cnn = torch.stack([m.nodes.cnn_features(images) for m in self.member_functions()])
        h0, s = fused.nodes(cnn, bits, coords, motion)
        return h0.transpose(0, 1).reshape(len(coords), -1), s.mean(0)

    def score(self, h0: torch.Tensor, coords: torch.Tensor, cand: Candidates
              ) -> tuple[torch.Tensor, torch.Tensor]:
        if len(cand.inst) == 0:
            return h0.new_zeros(0), h0.new_zeros(0, self.encoder.z_dim)
        idx = torch.as_tensor(cand.inst)
        fused = self._stacks.get(self)
        if fused is not None:
            members = len(self.members)
            b, z = fused.graph(stacked.split_members(h0, members)[:, idx], coords[idx])
            return b.mean(0) + cand.part, z[0]
        bs, zs = [], []
        for m, h in zip(self.member_functions(), h0.split(self.hidden, dim=-1), strict=True):
            z = m.encoder(h[idx], coords[idx])
            bs.append(m.selector(z))
            zs.append(z)
        return torch.stack(bs).mean(0) + cand.part, zs[0]


@dataclass
class _EnsembleStacks:
    nodes: stacked.StackedNodeHeads
    graph: stacked.StackedGraphEncoder


def _ensemble_stacks(ens: EnsembleFunction) -> _EnsembleStacks:
    members = ens.member_functions()
    return _EnsembleStacks(
        stacked.StackedNodeHeads([m.nodes for m in members], [m.node_head for m in members]),
        stacked.StackedGraphEncoder([m.encoder for m in members], [m.selector for m in members]))
