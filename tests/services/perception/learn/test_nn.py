"""Encoder invariances and pruned selection against exhaustive selection."""

from __future__ import annotations

import numpy as np
import torch
from covgs_perception.learn.nn import PruneSizes, TaskFunction


def _inputs(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray]:
    g = np.random.default_rng(seed)
    patches = torch.as_tensor(g.integers(0, 255, (n, 16, 16, 3)).astype(np.uint8))
    bits = torch.as_tensor(g.choice([-1.0, 1.0], (n, 256)).astype(np.float32))
    xy = g.uniform(0, 320, (n, 2))
    coords = torch.as_tensor((xy / 160 - 1).astype(np.float32))
    return patches, bits, coords, xy


def test_readout_is_invariant_to_swapping_a_lines_points() -> None:
    torch.manual_seed(0)
    for kind, swaps in (("line_to_line", ([1, 0, 2, 3], [0, 1, 3, 2], [1, 0, 3, 2])),
                        ("point_to_line", ([0, 2, 1],))):
        fn = TaskFunction(kind).eval()
        patches, bits, coords, _ = _inputs(8)
        with torch.no_grad():
            h0, _ = fn.node_inputs(patches, bits, coords)
            k = fn.struct.n_nodes
            idx = torch.as_tensor(np.random.default_rng(1).choice(8, (5, k), replace=True))
            z = fn.encoder(h0[idx], coords[idx])
            for perm in swaps:
                p = torch.as_tensor(perm)
                z2 = fn.encoder(h0[idx][:, p], coords[idx][:, p])
                torch.testing.assert_close(z2, z, rtol=1e-5, atol=1e-5)


def test_tool_and_target_are_not_interchangeable() -> None:
    torch.manual_seed(0)
    fn = TaskFunction("point_to_point").eval()
    patches, bits, coords, _ = _inputs(4)
    with torch.no_grad():
        h0, _ = fn.node_inputs(patches, bits, coords)
        idx = torch.tensor([[0, 1]])
        z = fn.encoder(h0[idx], coords[idx])
        z_swapped = fn.encoder(h0[idx][:, [1, 0]], coords[idx][:, [1, 0]])
    assert not torch.allclose(z, z_swapped)


def _scores_by_instance(fn: TaskFunction, h0: torch.Tensor, coords: torch.Tensor, cand) -> dict:
    b, _ = fn.score(h0, coords, cand)
    out = {}
    for row, s in zip(cand.inst.tolist(), b.tolist(), strict=True):
        k = fn.struct.n_nodes
        key = (tuple(sorted(row[:2])), tuple(sorted(row[2:]))) if k == 4 else tuple(row)
        out[key] = s
    return out


def test_pruned_selection_equals_exhaustive_when_the_prune_covers_all() -> None:
    torch.manual_seed(0)
    for kind, n in (("point_to_point", 9), ("line_to_line", 8), ("point_to_line", 7)):
        fn = TaskFunction(kind).eval()
        patches, bits, coords, xy = _inputs(n, seed=2)
        with torch.no_grad():
            h0, ns = fn.node_inputs(patches, bits, coords)
            ex = fn.exhaustive(h0, coords, ns, xy, 10.0)
            pr = fn.candidates(h0, coords, ns, xy, PruneSizes(nodes=n, lines=n * n,
                                                              min_line_length=10.0))
            s_ex = _scores_by_instance(fn, h0, coords, ex)
            s_pr = _scores_by_instance(fn, h0, coords, pr)
        assert len(ex.inst) == len(pr.inst) and set(s_ex) == set(s_pr), kind
        for key, v in s_ex.items():
            assert abs(s_pr[key] - v) < 1e-4, kind
        assert max(s_ex, key=lambda k: s_ex[k]) == max(s_pr, key=lambda k: s_pr[k]), kind


def test_pruning_keeps_the_best_instance_it_can_see() -> None:
    """With M < N the pruned top-1 is the best among the instances of the top-M parts."""
    torch.manual_seed(0)
    fn = TaskFunction("point_to_point").eval()
    patches, bits, coords, xy = _inputs(30, seed=3)
    with torch.no_grad():
        h0, ns = fn.node_inputs(patches, bits, coords)
        pr = fn.candidates(h0, coords, ns, xy, PruneSizes(nodes=6))
        assert len(pr.inst) <= 36
        top_tool = set(np.argsort(-ns[:, 0].numpy())[:6].tolist())
        assert set(pr.inst[:, 0].tolist()) <= top_tool


def test_motion_is_a_node_input_only_when_asked_for() -> None:
    torch.manual_seed(0)
    patches, bits, coords, _ = _inputs(6)
    still, fast = torch.zeros(6), torch.full((6,), 2.0)
    with_motion = TaskFunction("point_to_point", use_motion=True)
    h_still, _ = with_motion.node_inputs(patches, bits, coords, still)
    h_fast, _ = with_motion.node_inputs(patches, bits, coords, fast)
    assert not torch.allclose(h_still, h_fast)
    torch.testing.assert_close(with_motion.node_inputs(patches, bits, coords)[0], h_still)
    without = TaskFunction("point_to_point")
    torch.testing.assert_close(without.node_inputs(patches, bits, coords, still)[0],
                               without.node_inputs(patches, bits, coords, fast)[0])
