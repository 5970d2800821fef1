"""Encoder invariances and pruned selection against exhaustive selection."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from covgs_perception.learn.nn import (
    STRIP_SAMPLES,
    EnsembleFunction,
    PruneSizes,
    TaskFunction,
    _channels_last,
    sample_strips,
    strip_features,
)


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


def test_a_tool_lines_minimum_length_keeps_its_short_lines_out_on_both_paths() -> None:
    torch.manual_seed(0)
    fn = TaskFunction("line_to_line").eval()
    n = 8
    patches, bits, coords, xy = _inputs(n, seed=2)
    with torch.no_grad():
        h0, ns = fn.node_inputs(patches, bits, coords)
        both = fn.exhaustive(h0, coords, ns, xy, 10.0)
        ex = fn.exhaustive(h0, coords, ns, xy, 10.0, tool_min_line_length=40.0)
        pr = fn.candidates(h0, coords, ns, xy, PruneSizes(
            nodes=n, lines=n * n, min_line_length=10.0, tool_min_line_length=40.0))
    for cand in (ex, pr):
        tool = np.linalg.norm(xy[cand.inst[:, 0]] - xy[cand.inst[:, 1]], axis=1)
        target = np.linalg.norm(xy[cand.inst[:, 2]] - xy[cand.inst[:, 3]], axis=1)
        assert tool.min() >= 40.0 and target.min() < 40.0  # the target's lines as before
    assert 0 < len(ex.inst) < len(both.inst)
    assert set(_scores_by_instance(fn, h0, coords, ex)) == set(
        _scores_by_instance(fn, h0, coords, pr))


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


def test_a_context_patch_is_a_node_input_only_when_asked_for() -> None:
    torch.manual_seed(0)
    patches, bits, coords, _ = _inputs(6)
    g = np.random.default_rng(1)
    ctx_a = torch.as_tensor(g.integers(0, 255, (6, 16, 16, 3)).astype(np.uint8))
    ctx_b = torch.as_tensor(g.integers(0, 255, (6, 16, 16, 3)).astype(np.uint8))
    with_ctx = TaskFunction("point_to_point", context=True)
    h_a, _ = with_ctx.node_inputs(torch.cat([patches, ctx_a], -1), bits, coords)
    h_b, _ = with_ctx.node_inputs(torch.cat([patches, ctx_b], -1), bits, coords)
    assert h_a.shape == (6, 32) and not torch.allclose(h_a, h_b)
    with pytest.raises(ValueError, match="6 channels"):
        with_ctx.node_inputs(patches, bits, coords)
    with pytest.raises(ValueError, match="3 channels"):
        TaskFunction("point_to_point").node_inputs(torch.cat([patches, ctx_a], -1), bits, coords)


def test_a_pooled_context_patch_is_its_squares_means_scaled_like_a_patch() -> None:
    g = np.random.default_rng(2)
    patches = torch.as_tensor(g.integers(0, 255, (3, 16, 16, 3)).astype(np.uint8))
    x = _channels_last(patches, 2)
    assert x.shape == (3, 3, 8, 8) and x.is_contiguous(memory_format=torch.channels_last)
    block = patches[1, 4:6, 10:12, 2].float().mean() / 255.0 - 0.5
    torch.testing.assert_close(x[1, 2, 2, 5], block)
    torch.testing.assert_close(_channels_last(patches)[0, 1, 3, 7],
                               patches[0, 3, 7, 1].float() / 255.0 - 0.5)
    x4 = _channels_last(patches, 4)
    assert x4.shape == (3, 3, 4, 4)
    torch.testing.assert_close(x4[2, 0, 3, 1],
                               patches[2, 12:16, 4:8, 0].float().mean() / 255.0 - 0.5)


@pytest.mark.parametrize("line_pixels", [True, False])
def test_an_ensemble_shares_its_inputs_and_scores_as_its_members_on_their_own(
        line_pixels: bool) -> None:
    torch.manual_seed(3)
    members = [TaskFunction("line_to_line", line_pixels=line_pixels, context=True,
                            context_pool=2).eval() for _ in range(3)]
    ens = EnsembleFunction(members)
    patches, bits, coords, _ = _inputs(10, seed=6)
    g = np.random.default_rng(7)
    patches = torch.cat([patches, torch.as_tensor(g.integers(0, 255, (10, 16, 16, 3))
                                                  .astype(np.uint8))], -1)
    img = torch.rand(3, 160, 160) - 0.5
    lines = torch.tensor([[0, 1], [2, 5], [7, 3], [9, 4]])
    with torch.no_grad():
        h0, ns = ens.node_inputs(patches, bits, coords)
        own = [m.node_inputs(patches, bits, coords) for m in members]  # each from the raw patches
        torch.testing.assert_close(h0, torch.cat([h for h, _ in own], -1))
        torch.testing.assert_close(ns, torch.stack([s for _, s in own]).mean(0))
        assert ens.line_head is not None
        mean = torch.stack([m.line_head(h, coords, s, lines, img) for m, (h, s)
                            in zip(members, own, strict=True) if m.line_head is not None]).mean(0)
        torch.testing.assert_close(ens.line_head(h0, coords, ns, lines, img), mean)
        # patches prepared for one encoder are refused by an encoder of another make
        prepared = ens.prepare_patches(patches)
        with pytest.raises(ValueError, match="another node encoder"):
            TaskFunction("line_to_line", context=True).node_inputs(prepared, bits, coords)


def _line_function() -> tuple[TaskFunction, torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray]:
    """An untrained line-to-line function and its node inputs on 40 random features:
    (function, h0, node scores, coords, xy)."""
    torch.manual_seed(0)
    fn = TaskFunction("line_to_line").eval()
    patches, bits, coords, xy = _inputs(40, seed=4)
    with torch.no_grad():
        h0, ns = fn.node_inputs(patches, bits, coords)
    return fn, h0, ns, coords, xy


def test_a_kept_instances_parts_pair_with_every_part_of_the_other_role() -> None:
    fn, h0, ns, coords, xy = _line_function()
    sizes = PruneSizes(nodes=6, lines=5, min_line_length=10.0)
    with torch.no_grad():
        plain = fn.candidates(h0, coords, ns, xy, sizes)
        worst = np.argsort(ns[:, 0].numpy())[:2]  # the tool line no prune would keep
        target = plain.inst[0, 2:]
        keep = np.concatenate([np.sort(worst), target])
        kept = fn.candidates(h0, coords, ns, xy, sizes, keep=keep)
        exact = fn.part_scores(h0, coords, ns, kept.inst)
    tools = {tuple(r) for r in kept.inst[:, :2].tolist()}
    assert tuple(np.sort(worst).tolist()) not in {tuple(r) for r in plain.inst[:, :2].tolist()}
    # the kept tool line pairs with every target line of the prune, and the plain candidates
    # are all still there, scored as before
    with_kept = kept.inst[(kept.inst[:, :2] == np.sort(worst)).all(axis=1)]
    assert {tuple(r) for r in with_kept[:, 2:].tolist()} >= {
        tuple(r) for r in plain.inst[:, 2:].tolist() if not set(r) & set(worst.tolist())}
    assert tools >= {tuple(r) for r in plain.inst[:, :2].tolist()}
    torch.testing.assert_close(kept.part, exact, rtol=1e-5, atol=1e-5)


def test_strips_sample_along_and_beside_a_line() -> None:
    # a 20 x 40 line image (the full image 40 x 80): a bright vertical band, columns 9 to 11
    img = torch.full((3, 20, 40), -0.5)
    img[:, :, 9:12] = 0.5
    img[1, :, 12:] = 0.0  # green to the band's right only
    half = torch.tensor([39 / 2, 19 / 2])
    pix = torch.tensor([[10.0, 2.0], [10.0, 17.0], [30.0, 10.0]])  # line-image pixels
    coords = pix / half - 1.0
    st = sample_strips(img, coords, torch.tensor([[0, 1], [1, 0], [0, 2]]), offset=3.0)
    assert st.shape == (3, STRIP_SAMPLES, 3, 3)
    assert torch.allclose(st[0, :, 1], torch.full((STRIP_SAMPLES, 3), 0.5))  # on the band
    # beside it: green to the right (side 0, along -n; n points left of a line going down),
    # dark to the left
    assert torch.allclose(st[0, :, 0, 1], torch.zeros(STRIP_SAMPLES))
    assert torch.allclose(st[0, :, 2], torch.full((STRIP_SAMPLES, 3), -0.5))
    # the line listed the other way: the samples reversed and the sides swapped
    torch.testing.assert_close(st[1], st[0].flip(0).flip(1))
    assert not torch.allclose(st[2, :, 1], st[0, :, 1])  # a line leaving the band
    # the scorer's inputs: no spread along the band, the population spread off it
    feats = strip_features(img, coords, torch.tensor([[0, 1], [1, 0], [0, 2]]))
    assert feats.samples.shape == (3, STRIP_SAMPLES, 9) and feats.spread.shape == (3, 3)
    torch.testing.assert_close(feats.spread[0], torch.zeros(3))
    full = sample_strips(img, coords, torch.tensor([[0, 2]]))[0, :, 1]
    torch.testing.assert_close(feats.spread[2], full.std(dim=0, correction=0))


def test_a_line_scorer_that_reads_pixels_is_symmetric_and_needs_the_image() -> None:
    torch.manual_seed(0)
    fn = TaskFunction("line_to_line", line_pixels=True).eval()
    patches, bits, coords, xy = _inputs(12, seed=5)
    img = torch.rand(3, 160, 160) - 0.5
    lines = torch.tensor([[0, 1], [2, 5], [7, 3]])
    assert fn.line_head is not None
    with torch.no_grad():
        h0, ns = fn.node_inputs(patches, bits, coords)
        s = fn.line_head(h0, coords, ns, lines, img)
        torch.testing.assert_close(fn.line_head(h0, coords, ns, lines.flip(1), img), s)
        other = fn.line_head(h0, coords, ns, lines, img.flip(2))
        assert not torch.allclose(other, s)  # the pixels along the line count
        with pytest.raises(ValueError, match="line image"):
            fn.line_head(h0, coords, ns, lines)
        cand = fn.candidates(h0, coords, ns, xy, PruneSizes(nodes=6, lines=5), image=img)
        torch.testing.assert_close(cand.part, fn.part_scores(h0, coords, ns, cand.inst, img))


def test_line_roles_prune_to_their_own_number_of_nodes() -> None:
    torch.manual_seed(0)
    fn = TaskFunction("point_to_line").eval()
    patches, bits, coords, xy = _inputs(40, seed=6)
    with torch.no_grad():
        h0, ns = fn.node_inputs(patches, bits, coords)
        cand = fn.candidates(h0, coords, ns, xy, PruneSizes(nodes=4, line_nodes=10, lines=400,
                                                            min_line_length=0.0))
    s = ns.numpy()
    assert set(cand.inst[:, 0].tolist()) == set(np.argsort(-s[:, 0])[:4].tolist())
    assert set(cand.inst[:, 1:].reshape(-1).tolist()) == set(np.argsort(-s[:, 1])[:10].tolist())


def test_the_instance_prune_keeps_the_best_part_sums_and_the_kept_instance() -> None:
    fn, h0, ns, coords, xy = _line_function()
    sizes = PruneSizes(nodes=8, lines=6, min_line_length=10.0)
    with torch.no_grad():
        every = fn.candidates(h0, coords, ns, xy, sizes)
        assert len(every.inst) > 20
        few = fn.candidates(h0, coords, ns, xy, dataclasses.replace(sizes, instances=10))
        best = np.argsort(-every.part.numpy(), kind="stable")[:10]
        assert len(few.inst) == 10
        assert {tuple(r) for r in few.inst.tolist()} == {tuple(r) for r in every.inst[best].tolist()}
        torch.testing.assert_close(few.part, fn.part_scores(h0, coords, ns, few.inst))
        # a held instance outside the ten survives, its line given in either order
        worst = every.inst[int(np.argmin(every.part.numpy()))]
        keep = np.concatenate([worst[:2][::-1], worst[2:]])
        held = fn.candidates(h0, coords, ns, xy, dataclasses.replace(sizes, instances=10),
                             keep=keep)
    assert (held.inst == worst).all(axis=1).any()
    # and so does every pairing of its tool line and of its target line
    pools = fn.candidates(h0, coords, ns, xy, sizes, keep=keep)
    for cols in ((0, 1), (2, 3)):
        want = {tuple(r) for r in pools.inst.tolist() if tuple(r[c] for c in cols) == tuple(worst[list(cols)])}
        assert want and want <= {tuple(r) for r in held.inst.tolist()}
    assert len(held.inst) < len(pools.inst)
