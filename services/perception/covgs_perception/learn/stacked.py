"""An ensemble's members run as one: each layer's weights stacked, one batched call a layer.

An :class:`~covgs_perception.learn.nn.EnsembleFunction` of M members ran every layer of every
member on its own: at N = 200 features a frame's PP and LL selection made 168 small matrix
products and 146 index ops, and torch's per-call cost was a large share of the time outside
the patch CNNs. Here the members' weights of each linear layer and GRU cell are stacked, and
a layer runs once for all members as a batched product (``torch.baddbmm``); an input the
members share (the ORB bits) goes through the first layer as one product with the members'
weights side by side. Stacked: the node encoders' MLPs and node heads, the graph encoders
and the selectors. Left per member: the convolutions, bound by arithmetic (a grouped
convolution over the members was no faster), and the line heads, whose products over a
thousand lines a role are large enough that stacking them ran slower (the transposes between
a shared input's layout and the members' cost more than the calls saved).

This is inference only and gives the members' outputs to float rounding (the tests compare
it with the members on their own); the ensemble uses it when autograd is off and builds it
again when a parameter has changed in place.

Convention: a stacked tensor has the member first, ``(M, ...)``; the ensemble's node inputs
``h0`` are the members' side by side, ``(N, M * H)``, as
:meth:`~covgs_perception.learn.nn.EnsembleFunction.node_inputs` returns them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, cast

import torch
from torch import nn

from covgs_perception.learn.graphs import GraphStructure

if TYPE_CHECKING:  # nn imports this module
    from covgs_perception.learn.nn import GraphEncoder, NodeEncoder, Selector


class StackedMLP:
    """``M`` members' ``Sequential`` of ``Linear`` and ``ReLU`` layers, run together.

    .. math::
        y^{(m)} = W^{(m)}_L \\sigma(\\cdots \\sigma(W^{(m)}_1 x^{(m)} + b^{(m)}_1) \\cdots)
        + b^{(m)}_L

    Shapes:
        x (M, R, in), one input per member, or (R, in), one input for all -> (M, R, out)
    """

    def __init__(self, mlps: Sequence[nn.Module]) -> None:
        layers = [list(m.children()) if isinstance(m, nn.Sequential) else [m] for m in mlps]
        # per Linear: (M, in, out) and (M, 1, out) for baddbmm; the same side by side,
        # (in, M * out) and (1, M * out), for an input the members share
        self.steps: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None]
        self.steps = []
        for i, first in enumerate(layers[0]):
            if isinstance(first, nn.ReLU):
                self.steps.append(None)
            elif isinstance(first, nn.Linear):
                lins = [cast(nn.Linear, ls[i]) for ls in layers]
                w = torch.stack([f.weight for f in lins]).transpose(1, 2).contiguous()
                b = torch.stack([f.bias for f in lins])[:, None].contiguous()
                m, fin, fout = w.shape
                self.steps.append((w, b, w.permute(1, 0, 2).reshape(fin, m * fout),
                                   b.reshape(1, m * fout)))
            else:
                raise TypeError(f"a stacked MLP holds Linear and ReLU layers, not "
                                f"{type(first).__name__}")
        self.members = len(layers)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        wide = x.dim() == 2  # a shared input: (R, M * out) until a per-member layer
        shared = wide  # still before the first Linear
        for step in self.steps:
            if step is None:
                # in place on a product's own output (never on the caller's input); a ReLU
                # over the transposed view of a shared input's product took 20x as long
                x = torch.relu(x) if shared else torch.relu_(x)
            elif shared:
                _, _, w_wide, b_wide = step  # the members' weights side by side
                x = torch.addmm(b_wide, x, w_wide)
                shared = False
            else:
                w, b, _, _ = step
                if wide:
                    x = x.view(len(x), self.members, -1).transpose(0, 1).contiguous()
                    wide = False
                x = torch.baddbmm(b, x, w)
        if wide:
            x = x.view(len(x), self.members, -1).transpose(0, 1)
        return x


class StackedGRUCell:
    """``M`` members' ``nn.GRUCell`` (gates in torch's order r, z, n).

    .. math::
        r = \\sigma(W_{ir} a + b_{ir} + W_{hr} h + b_{hr}), \\;
        u = \\sigma(W_{iz} a + b_{iz} + W_{hz} h + b_{hz}), \\;
        n = \\tanh(W_{in} a + b_{in} + r \\odot (W_{hn} h + b_{hn})), \\;
        h' = (1 - u) \\odot n + u \\odot h

    Shapes:
        a (M, R, H), h (M, R, H) -> (M, R, H)
    """

    def __init__(self, cells: Sequence[nn.GRUCell]) -> None:
        self.w_ih = torch.stack([c.weight_ih for c in cells]).transpose(1, 2).contiguous()
        self.w_hh = torch.stack([c.weight_hh for c in cells]).transpose(1, 2).contiguous()
        self.b_ih = torch.stack([c.bias_ih for c in cells])[:, None].contiguous()
        self.b_hh = torch.stack([c.bias_hh for c in cells])[:, None].contiguous()

    def __call__(self, a: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        gi = torch.baddbmm(self.b_ih, a, self.w_ih)
        gh = torch.baddbmm(self.b_hh, h, self.w_hh)
        i_r, i_z, i_n = gi.chunk(3, dim=-1)
        h_r, h_z, h_n = gh.chunk(3, dim=-1)
        r = torch.sigmoid(i_r + h_r)
        u = torch.sigmoid(i_z + h_z)
        n = torch.tanh(i_n + r * h_n)
        return n + u * (h - n)


def split_members(h0: torch.Tensor, members: int) -> torch.Tensor:
    """The ensemble's node inputs side by side -> one block per member (a view).
    (N, M * H) -> (M, N, H)."""
    n = h0.shape[0]
    return h0.view(n, members, -1).transpose(0, 1)


class StackedGraphEncoder:
    """The members' :class:`~covgs_perception.learn.nn.GraphEncoder` and
    :class:`~covgs_perception.learn.nn.Selector`, run together.

    Shapes:
        h0 (M, B, k, H), coords (B, k, 2) -> relevance (M, B), z (M, B, d)
    """

    def __init__(self, encoders: Sequence[GraphEncoder], selectors: Sequence[Selector]
                 ) -> None:
        first = encoders[0]
        self.struct: GraphStructure = first.struct
        self.steps = int(first.steps)
        roles = first.roles
        self.role = torch.stack([e.role.weight[roles] for e in encoders])[:, None]  # (M,1,k,H)
        mp = first.mp
        self.src, self.dst, self.etype, self.agg = mp.src, mp.dst, mp.etype, mp.agg
        self.msg = StackedMLP([e.mp.msg for e in encoders])
        self.gru = StackedGRUCell([e.mp.gru for e in encoders])
        self.readout = StackedMLP([e.readout for e in encoders])
        self.selector = StackedMLP([s.mlp for s in selectors])
        self.groups = [list(g) for g in self.struct.groups]
        e = torch.as_tensor(self.struct.edges)
        self.edge_src, self.edge_dst = e[:, 0], e[:, 1]

    def __call__(self, h0: torch.Tensor, coords: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        m, b, k, hid = h0.shape
        h = h0 + self.role
        d = coords[:, self.edge_dst] - coords[:, self.edge_src]
        edge = torch.cat([d, d.norm(dim=-1, keepdim=True),
                          self.etype.expand(b, -1, -1)], dim=-1)  # (B, E, 5), shared
        n_edges = edge.shape[1]
        edge = edge.expand(m, -1, -1, -1)
        for _ in range(self.steps):
            x = torch.cat([h[:, :, self.src], h[:, :, self.dst], edge], dim=-1)
            msg = self.msg(x.reshape(m, b * n_edges, -1)).view(m, b, n_edges, hid)
            a = torch.einsum("ke,mbeh->mbkh", self.agg, msg)
            h = self.gru(a.reshape(m, b * k, hid), h.reshape(m, b * k, hid)).view(m, b, k, hid)
        pooled = []
        for g in self.groups:
            hg = h[:, :, g]
            pooled += [hg.mean(dim=2), hg.amax(dim=2)]
        z = self.readout(torch.cat(pooled, dim=-1))
        return self.selector(z).squeeze(-1), z


class StackedNodeHeads:
    """The members' node-encoder MLPs, ORB-descriptor layers and node heads (the CNNs run
    per member, see the module's note).

    Shapes:
        cnn_parts (M, N, C) the members' pooled CNN features, bits (N, 256), coords (N, 2),
        motion (N,) or None -> h0 (M, N, H), node scores (M, N, 2)
    """

    def __init__(self, encoders: Sequence[NodeEncoder], heads: Sequence[nn.Module]) -> None:
        first = encoders[0]
        self.use_coords, self.use_motion = first.use_coords, first.use_motion
        self.desc = None if first.desc is None else StackedMLP([e.desc for e in encoders])
        self.mlp = StackedMLP([e.mlp for e in encoders])
        self.head = StackedMLP(heads)

    def __call__(self, cnn_parts: torch.Tensor, bits: torch.Tensor, coords: torch.Tensor,
                 motion: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        m, n = cnn_parts.shape[:2]
        parts = [cnn_parts]
        if self.desc is not None:
            parts.append(self.desc(bits))
        if self.use_coords:
            parts.append(coords.expand(m, -1, -1))
        if self.use_motion:
            mo = torch.zeros(n) if motion is None else motion
            parts.append(mo[None, :, None].expand(m, -1, -1))
        h0 = self.mlp(torch.cat(parts, dim=-1))
        return h0, self.head(h0)
