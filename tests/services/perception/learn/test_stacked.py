"""The stacked members against the members run one by one."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from covgs_perception.learn.nn import Candidates, EnsembleFunction, TaskFunction
from covgs_perception.learn.stacked import StackedGRUCell, StackedMLP, split_members
from torch import nn


def _mlps(m: int, trailing_relu: bool) -> list[nn.Sequential]:
    def one() -> nn.Sequential:
        layers: list[nn.Module] = [nn.Linear(7, 5), nn.ReLU(), nn.Linear(5, 3)]
        return nn.Sequential(*(layers + [nn.ReLU()] if trailing_relu else layers))

    return [one() for _ in range(m)]


@pytest.mark.parametrize("trailing_relu", [False, True])
def test_a_stacked_mlp_gives_each_members_output_for_its_own_and_for_a_shared_input(
        trailing_relu: bool) -> None:
    torch.manual_seed(0)
    mlps = _mlps(3, trailing_relu)
    own = torch.randn(3, 11, 7)
    shared = torch.randn(11, 7)
    keep = shared.clone()
    with torch.no_grad():
        st = StackedMLP(mlps)
        torch.testing.assert_close(st(own), torch.stack([f(x) for f, x in zip(mlps, own, strict=True)]))
        out = st(shared)
        assert out.shape == (3, 11, 3)
        torch.testing.assert_close(out, torch.stack([f(shared) for f in mlps]))
    torch.testing.assert_close(shared, keep)  # the caller's input is left as it was
    if trailing_relu:
        assert (out >= 0).all() and (out == 0).any()


def test_a_stacked_mlp_takes_a_lone_linear_layer_and_refuses_other_layers() -> None:
    torch.manual_seed(1)
    lins = [nn.Linear(4, 2) for _ in range(2)]
    x = torch.randn(6, 4)
    with torch.no_grad():
        torch.testing.assert_close(StackedMLP(lins)(x), torch.stack([f(x) for f in lins]))
    with pytest.raises(TypeError, match="Tanh"):
        StackedMLP([nn.Sequential(nn.Linear(4, 2), nn.Tanh())] * 2)


def test_a_stacked_gru_cell_is_torchs_gru_cell_per_member() -> None:
    torch.manual_seed(2)
    cells = [nn.GRUCell(6, 6) for _ in range(4)]
    a, h = torch.randn(4, 9, 6), torch.randn(4, 9, 6)
    with torch.no_grad():
        out = StackedGRUCell(cells)(a, h)
        torch.testing.assert_close(out, torch.stack([c(x, y) for c, x, y in zip(cells, a, h, strict=True)]))


def test_split_members_undoes_the_ensembles_side_by_side_layout() -> None:
    blocks = torch.arange(2 * 5 * 3, dtype=torch.float32).reshape(2, 5, 3)
    side_by_side = torch.cat(list(blocks), dim=-1)  # (N, M * H), as node_inputs returns
    torch.testing.assert_close(split_members(side_by_side, 2), blocks)


def _ensemble(kind: str, seed: int = 3) -> tuple[EnsembleFunction, tuple[torch.Tensor, ...]]:
    torch.manual_seed(seed)
    members = [TaskFunction(kind, context=True, context_pool=2).eval() for _ in range(3)]
    g = np.random.default_rng(seed)
    n = 12
    patches = torch.as_tensor(g.integers(0, 255, (n, 16, 16, 6)).astype(np.uint8))
    bits = torch.as_tensor(g.choice([-1.0, 1.0], (n, 256)).astype(np.float32))
    coords = torch.as_tensor(g.uniform(-1, 1, (n, 2)).astype(np.float32))
    return EnsembleFunction(members), (patches, bits, coords)


def _instances(fn: TaskFunction, n: int = 12, k: int = 20) -> Candidates:
    g = np.random.default_rng(5)
    inst = np.stack([g.choice(n, fn.struct.n_nodes, replace=False) for _ in range(k)])
    return Candidates(inst, torch.as_tensor(g.normal(size=k).astype(np.float32)))


@pytest.mark.parametrize("kind", ["point_to_point", "line_to_line"])
def test_the_ensemble_scores_alike_with_its_members_stacked_or_one_by_one(kind: str) -> None:
    ens, (patches, bits, coords) = _ensemble(kind)
    cand = _instances(ens)
    with torch.no_grad():  # autograd off: the stacks
        h0, ns = ens.node_inputs(patches, bits, coords)
        b, z = ens.score(h0, coords, cand)
    h0_ref, ns_ref = ens.node_inputs(patches, bits, coords)  # autograd on: one by one
    b_ref, z_ref = ens.score(h0_ref, coords, cand)
    assert b_ref.requires_grad and not b.requires_grad
    torch.testing.assert_close(h0, h0_ref.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ns, ns_ref.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(b, b_ref.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(z, z_ref.detach(), rtol=1e-5, atol=1e-5)
    # and in inference mode, where the selection runs
    with torch.inference_mode():
        b_inf, _ = ens.score(*ens.node_inputs(patches, bits, coords)[:1], coords, cand)
    torch.testing.assert_close(b_inf, b)


def test_the_stacks_follow_a_change_of_the_members_weights_and_a_copys_own() -> None:
    ens, (patches, bits, coords) = _ensemble("point_to_point")
    cand = _instances(ens)

    def scores(fn: EnsembleFunction) -> torch.Tensor:
        with torch.no_grad():
            h0, _ = fn.node_inputs(patches, bits, coords)
            return fn.score(h0, coords, cand)[0]

    before = scores(ens)
    twin = copy.deepcopy(ens)
    with torch.no_grad():
        ens.member_functions()[1].selector.mlp[2].bias.add_(1.0)  # in place, as an optimiser
    after = scores(ens)
    torch.testing.assert_close(after, before + 1.0 / 3)  # one member of three, + 1 logit
    torch.testing.assert_close(scores(twin), before)  # the copy kept its own weights
    other = _ensemble("point_to_point", seed=9)[0]
    ens.load_state_dict(other.state_dict())
    torch.testing.assert_close(scores(ens), scores(other))
