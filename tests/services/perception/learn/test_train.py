"""TrainConfig validation, determinism, stop/resume, and a tiny run that learns."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from covgs_perception.learn.evaluate import evaluate_selection
from covgs_perception.learn.model import load_model
from covgs_perception.learn.nn import PruneSizes, TaskFunction
from covgs_perception.learn.train import (
    TrainCallbacks,
    TrainConfig,
    TrainingStopped,
    _clip,
    _multi_positive_ce,
    _part_losses,
    _subsample,
    augment_patches,
    lr_factor,
    train,
)
from synth import SynthDataset, write_folder

SMALL = {"batch_frames": 4, "sim_batch_frames": 4, "max_keypoints": 48, "train_nodes": 8,
         "explore_nodes": 8, "train_lines": 8, "explore_lines": 8, "run_keypoints": 60,
         "run_nodes": 12, "run_lines": 16, "n1": 4, "n2": 2, "frame_stride": 2,
         "ensemble": 1}


BAD_VALUES = [
    ("beta", {"beta": 1.5}),
    ("batch_frames", {"batch_frames": 3}),
    ("steps", {"steps": 0}),
    ("context", {"context": 1}),
    ("label_line_nodes", {"label_line_nodes": "sometimes"}),
    ("context_pool", {"context_pool": 3}),  # does not divide the 16 px patch
    ("lr_schedule", {"lr_schedule": "step"}),
    ("lr_final", {"lr_final": 1.5}),
    ("weight_average", {"weight_average": "swa"}),
    ("average_from", {"average_from": 1.0}),
    ("average_decay", {"average_decay": 1.0}),
    ("tool_frame_share", {"tool_frame_share": 1.5}),
    ("label_ignore_px", {"label_ignore_px": -1.0}),
]


@pytest.mark.parametrize(("field_name", "bad"), BAD_VALUES)
def test_config_refuses_a_bad_value_and_names_the_field(field_name: str,
                                                        bad: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=field_name):
        TrainConfig(**bad)  # type: ignore[arg-type]


def test_config_refuses_unknown_keys_and_round_trips() -> None:
    with pytest.raises(ValueError, match="bogus, nope"):
        TrainConfig.from_dict({"bogus": 1, "nope": 2})
    c = TrainConfig.from_dict({"seed": 3, "n1": 7})
    assert TrainConfig.from_dict(c.to_dict()) == c


def _data() -> list[SynthDataset]:
    return [SynthDataset("A", 2, length=24, seed=1), SynthDataset("B", 2, length=24, seed=2)]


def _weights(path: Path) -> list[torch.Tensor]:
    return [p.detach().clone() for p in load_model(path).functions.parameters()]


def test_deterministic_stop_and_resume(tmp_path: Path, cache_dir: str) -> None:
    cfg = TrainConfig.from_dict({**SMALL, "steps": 8, "checkpoint_every": 3,
                                 "cache_dir": cache_dir, "seed": 5})
    a = train(cfg, _data(), tmp_path / "a.pt")
    b = train(cfg, _data(), tmp_path / "b.pt")
    for x, y in zip(_weights(a.model_path), _weights(b.model_path), strict=True):
        torch.testing.assert_close(x, y)
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] == 6  # stop before step 5

    ck = tmp_path / "c.ckpt"
    with pytest.raises(TrainingStopped):
        train(cfg, _data(), tmp_path / "c.pt", TrainCallbacks(should_stop=stop), checkpoint=ck)
    assert ck.exists() and not (tmp_path / "c.pt").exists()
    seen: list[int] = []
    c = train(cfg, _data(), tmp_path / "c.pt",
              TrainCallbacks(on_progress=lambda s, t: seen.append(s)), checkpoint=ck, resume=True)
    assert seen[0] == 6 and seen[-1] == 8
    for x, y in zip(_weights(a.model_path), _weights(c.model_path), strict=True):
        torch.testing.assert_close(x, y)
    info = load_model(c.model_path).info
    assert info["config"]["seed"] == 5 and len(info["datasets"]) == 2 and info["metrics"]


def test_the_cosine_schedule_runs_from_one_to_lr_final_on_the_step_alone() -> None:
    cos = TrainConfig(steps=5, lr_schedule="cosine", lr_final=0.1)
    # 0.1 + 0.9 (1 + cos(pi s / 4)) / 2 for s = 0..4
    want = [1.0, 0.1 + 0.45 * (1 + np.sqrt(0.5)), 0.55, 0.1 + 0.45 * (1 - np.sqrt(0.5)), 0.1]
    np.testing.assert_allclose([lr_factor(cos, s) for s in range(5)], want, atol=1e-12)
    assert lr_factor(cos, 99) == pytest.approx(0.1)  # past the end: the last value
    assert lr_factor(TrainConfig(steps=5), 3) == 1.0  # constant (the default)
    assert lr_factor(TrainConfig(steps=1, lr_schedule="cosine"), 0) == 1.0


def test_a_cosine_run_differs_from_a_constant_one_and_resumes_on_its_curve(
        tmp_path: Path, cache_dir: str) -> None:
    base = {**SMALL, "steps": 6, "checkpoint_every": 2, "cache_dir": cache_dir, "seed": 5}
    const = train(TrainConfig.from_dict(base), _data(), tmp_path / "k.pt")
    cfg = TrainConfig.from_dict({**base, "lr_schedule": "cosine", "lr_final": 0.0})
    cos = train(cfg, _data(), tmp_path / "c.pt")
    assert any(not torch.equal(x, y) for x, y in
               zip(_weights(const.model_path), _weights(cos.model_path), strict=True))
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] == 4  # stop before step 3 (the checkpoint of step 3 is written then)

    ck = tmp_path / "r.ckpt"
    with pytest.raises(TrainingStopped):
        train(cfg, _data(), tmp_path / "r.pt", TrainCallbacks(should_stop=stop), checkpoint=ck)
    resumed = train(cfg, _data(), tmp_path / "r.pt", checkpoint=ck, resume=True)
    for x, y in zip(_weights(cos.model_path), _weights(resumed.model_path), strict=True):
        torch.testing.assert_close(x, y)


def test_the_averaged_weights_are_the_mean_of_the_steps_they_cover(
        tmp_path: Path, cache_dir: str) -> None:
    base = {**SMALL, "checkpoint_every": 2, "cache_dir": cache_dir, "seed": 5}

    def run(name: str, **over: object) -> list[torch.Tensor]:
        cfg = TrainConfig.from_dict({**base, **over})
        return _weights(train(cfg, _data(), tmp_path / f"{name}.pt").model_path)

    # a run of s steps ends with the weights of step s - 1 of any longer run: the training
    # does not depend on its length or on the averaging
    w3, w4 = run("s3", steps=3), run("s4", steps=4)
    uniform = run("u", steps=4, weight_average="uniform", average_from=0.5)  # steps 2 and 3
    ema = run("e", steps=4, weight_average="ema", average_from=0.5, average_decay=0.75)
    assert any(not torch.allclose(a, b) for a, b in zip(w3, w4, strict=True))
    for a, b, u, e in zip(w3, w4, uniform, ema, strict=True):
        torch.testing.assert_close(u, (a + b) / 2)
        torch.testing.assert_close(e, 0.75 * a + 0.25 * b)
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] == 4  # stop before step 3, inside the averaged stretch

    cfg = TrainConfig.from_dict({**base, "steps": 4, "weight_average": "uniform",
                                 "average_from": 0.5})
    ck = tmp_path / "r.ckpt"
    with pytest.raises(TrainingStopped):
        train(cfg, _data(), tmp_path / "r.pt", TrainCallbacks(should_stop=stop), checkpoint=ck)
    resumed = _weights(train(cfg, _data(), tmp_path / "r.pt", checkpoint=ck,
                             resume=True).model_path)
    for u, r in zip(uniform, resumed, strict=True):
        torch.testing.assert_close(u, r)


@pytest.mark.slow
def test_tiny_training_lowers_the_objective_and_beats_random(tmp_path: Path,
                                                              cache_dir: str) -> None:
    data = [SynthDataset(h, 3, length=32, seed=i) for i, h in enumerate("AB")]
    # enough keypoints that the small synthetic faces get one in most frames; the synthetic
    # scene draws its objects at the simulator's 640 x 480 pixel sizes (mining_scale 1)
    cfg = TrainConfig.from_dict({**SMALL, "steps": 90, "cache_dir": cache_dir, "seed": 0,
                                 "max_keypoints": 96, "run_keypoints": 120,
                                 "mining_scale": 1.0})
    hist: dict[str, list[float]] = {}
    res = train(cfg, data, tmp_path / "m.pt",
                TrainCallbacks(on_metric=lambda k, v, s: hist.setdefault(k, []).append(v)))
    curve = np.array(hist["loss/point_to_point/ce"])  # towards the demonstrations' answer
    assert curve[-15:].mean() < curve[:15].mean()
    model = load_model(res.model_path)
    ev = evaluate_selection(model, [SynthDataset(h, 1, length=32, seed=i)
                                    for i, h in enumerate("AB")], keep_frames=False)
    acc = {(r["method"], r["hammer"]): r["acc"] for r in ev["results"]
           if r["constraint"] == "point_to_point"}
    for h in "AB":
        assert acc[("covgs", h)] > acc[("random", h)] + 0.2, acc


@pytest.mark.slow
def test_an_ensemble_trains_its_members_in_processes_and_resumes(tmp_path: Path,
                                                                 cache_dir: str) -> None:
    folders = [write_folder(ds, tmp_path / f"ds{i}") for i, ds in enumerate(_data())]
    cfg = TrainConfig.from_dict({**SMALL, "steps": 4, "checkpoint_every": 2, "ensemble": 2,
                                 "cache_dir": cache_dir, "seed": 5})
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] >= 2

    ck = tmp_path / "e.ckpt"
    with pytest.raises(TrainingStopped):
        train(cfg, folders, tmp_path / "e.pt", TrainCallbacks(should_stop=stop), checkpoint=ck)
    assert not (tmp_path / "e.pt").exists() and ck.exists()
    seen: list[tuple[int, int]] = []
    logs: list[str] = []
    res = train(cfg, folders, tmp_path / "e.pt",
                TrainCallbacks(on_progress=lambda s, t: seen.append((s, t)), on_log=logs.append),
                checkpoint=ck, resume=True)
    assert seen[-1] == (4, 4)  # the members' mean step
    assert any(line.startswith("[member 1]") for line in logs)
    assert "member1/train_seconds" in res.metrics
    # the shared preparation's part of the run, and each member's own data loading
    assert 0 <= res.metrics["prep_seconds"] <= res.metrics["train_seconds"]
    assert 0 < res.metrics["member1/data_seconds"] <= res.metrics["member1/train_seconds"]
    model = load_model(res.model_path)
    assert len(model.info["members"]) == 2 and model.info["config"]["ensemble"] == 2
    assert [p.name for p in tmp_path.iterdir() if "member" in p.name and p.suffix == ".pt"] == []
    # open dataset objects: the members one after the other in this process; they are the
    # runs of seeds 5 and 6
    seen.clear()
    seq = train(cfg, _data(), tmp_path / "seq.pt",
                TrainCallbacks(on_progress=lambda s, t: seen.append((s, t))))
    assert seen[-1] == (4, 4)
    single = train(TrainConfig.from_dict({**cfg.to_dict(), "ensemble": 1, "seed": 6}),
                   _data(), tmp_path / "six.pt")
    fns = load_model(seq.model_path)._fns
    member1 = [p for f in fns for p in f.members[1].parameters()]
    for x, y in zip(member1, _weights(single.model_path), strict=True):
        torch.testing.assert_close(x.detach(), y)


def test_line_pixels_add_line_images_to_a_cache_and_train(tmp_path: Path, cache_dir: str
                                                          ) -> None:
    from covgs_perception.learn import data

    cfg = TrainConfig.from_dict({**SMALL, "steps": 3, "cache_dir": cache_dir,
                                 "line_pixels": False})
    assert not load_model(train(cfg, _data(), tmp_path / "plain.pt").model_path).cfg.line_pixels
    stamps = {p: p.stat().st_mtime_ns for p in Path(cache_dir).rglob("*.npz")}
    assert stamps and not any(p.name.endswith(".lines.npz") for p in stamps)
    lp = TrainConfig.from_dict({**cfg.to_dict(), "line_pixels": True})
    res = train(lp, _data(), tmp_path / "lines.pt")
    after = {p: p.stat().st_mtime_ns for p in Path(cache_dir).rglob("*.npz")}
    # the features' files are reused as they are, the line images are added beside them
    assert all(after[p] == t for p, t in stamps.items())
    assert sorted(p for p in after if p not in stamps) == sorted(
        p.with_name(p.name.replace(".npz", ".lines.npz")) for p in stamps)
    opened = data.open_dataset(_data()[0])
    v = data.prepare_dataset(opened, 0, lp.prep_config(), cache_dir)[0]
    assert v.line_images is not None and v.line_images.shape[0] == v.n_frames
    assert v.line_images.shape[1:] == (v.size[1] // 2, v.size[0] // 2, 3)
    model = load_model(res.model_path)
    assert model.cfg.line_pixels
    img = next(iter(_data()[0].frames(0))).images["cam0"]
    blocks = model.select({"cam0": img})
    assert [b.kind for b in blocks] == ["point_to_point", "line_to_line"]
    assert np.isfinite(blocks[1].error).all()


def test_augmented_patches_are_the_squares_symmetries_of_the_originals() -> None:
    rng = np.random.default_rng(0)
    patches = torch.from_numpy(rng.integers(0, 255, (200, 6, 6, 3), dtype=np.uint8))
    out = augment_patches(patches, np.random.default_rng(1))
    assert out.shape == patches.shape and out.dtype == patches.dtype
    seen = set()
    for p, q in zip(patches, out, strict=True):
        images = [torch.rot90(p, k, dims=(0, 1)) for k in range(4)]
        images += [torch.flip(x, dims=(1,)) for x in images]
        match = [i for i, x in enumerate(images) if torch.equal(x, q)]
        assert match, "every output is a turn or mirror image of its input"
        seen.add(match[0])
    assert seen == set(range(8))


def test_clip_each_bounds_each_constraints_gradient_on_its_own() -> None:
    def functions() -> torch.nn.ModuleList:
        fns = torch.nn.ModuleList([torch.nn.Linear(4, 1), torch.nn.Linear(4, 1)])
        for fn, scale in zip(fns, (100.0, 0.1), strict=True):  # one large gradient, one small
            for p in fn.parameters():
                p.grad = torch.full_like(p, scale)
        return fns

    def norm(fn: torch.nn.Module) -> float:
        grads = [p.grad.norm() for p in fn.parameters() if p.grad is not None]
        return float(torch.linalg.vector_norm(torch.stack(grads)))

    small = norm(functions()[1])
    joint, each = functions(), functions()
    _clip(joint, TrainConfig(grad_clip=5.0, clip_each=False))
    _clip(each, TrainConfig(grad_clip=5.0, clip_each=True))
    assert norm(each[0]) == pytest.approx(5.0, rel=1e-4)
    assert norm(each[1]) == pytest.approx(small)  # under the bound: its step is its own
    assert np.hypot(norm(joint[0]), norm(joint[1])) == pytest.approx(5.0, rel=1e-4)
    assert norm(joint[1]) < 0.05 * small  # the joint norm shrinks the small one's step too


def _random_frame(kind: str, n: int = 12) -> tuple[TaskFunction, torch.Tensor, torch.Tensor,
                                                   torch.Tensor, np.ndarray, Any]:
    """An untrained function of ``kind`` on ``n`` random features: fn, h0, node scores,
    coords, xy and its candidates (every node kept)."""
    torch.manual_seed(0)
    fn = TaskFunction(kind)
    g = np.random.default_rng(0)
    patches = torch.as_tensor(g.integers(0, 255, (n, 16, 16, 3)).astype(np.uint8))
    bits = torch.as_tensor(g.choice([-1.0, 1.0], (n, 256)).astype(np.float32))
    xy = g.uniform(0, 320, (n, 2))
    coords = torch.as_tensor((xy / 160 - 1).astype(np.float32))
    h0, ns = fn.node_inputs(patches, bits, coords)
    cand = fn.candidates(h0, coords, ns, xy, PruneSizes(nodes=n, lines=16, min_line_length=1.0))
    return fn, h0, ns, coords, xy, cand


def test_tool_line_nodes_train_the_line_roles_node_scorer() -> None:
    n = 12
    fn, h0, ns, coords, xy, cand = _random_frame("line_to_line", n)
    no_tool_lines = [np.zeros((0, 2), np.int64), np.array([[0, 1]], np.int64)]
    plain = _part_losses(fn, h0, coords, ns, xy, cand, no_tool_lines)
    more = _part_losses(fn, h0, coords, ns, xy, cand, no_tool_lines,
                        line_nodes=np.array([3, 5]))
    assert len(more) == len(plain) + 1  # the tool role's node term, with no tool line at all
    expected = torch.logsumexp(ns[:, 0], 0) - torch.logsumexp(ns[[3, 5], 0], 0)
    torch.testing.assert_close(more[0], expected)  # the tool role comes first
    more[0].backward()  # it reaches the node scorer
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in fn.parameters())


def test_ignored_entries_are_neither_positives_nor_negatives() -> None:
    scores = torch.tensor([2.0, 0.5, 1.0, -1.0, 3.0])
    positive = np.array([True, False, False, False, False])
    ignore = np.array([True, False, True, False, True])  # a positive stays one
    got = _multi_positive_ce(scores, positive, ignore)
    assert got is not None
    keep = [0, 1, 3]
    torch.testing.assert_close(got, torch.logsumexp(scores[keep], 0) - scores[0])
    plain = _multi_positive_ce(scores, positive)
    assert plain is not None and float(got) < float(plain)  # fewer competitors
    torch.testing.assert_close(_multi_positive_ce(scores, positive, np.zeros(5, bool)), plain)


def test_the_point_tool_roles_ignored_features_leave_its_node_term() -> None:
    n = 12
    fn, h0, ns, coords, xy, cand = _random_frame("point_to_point", n)
    parts = [np.array([[2]]), np.array([[7]])]
    out = _part_losses(fn, h0, coords, ns, xy, cand, parts, tool_ignore=np.array([4, 5]))
    keep = [i for i in range(n) if i not in (4, 5)]
    torch.testing.assert_close(out[0], torch.logsumexp(ns[keep, 0], 0) - ns[2, 0])
    torch.testing.assert_close(out[1], torch.logsumexp(ns[:, 1], 0) - ns[7, 1])  # target: all


def test_the_subsample_keeps_the_labels_and_maps_the_ignored_it_kept(cache_dir: str) -> None:
    from covgs_perception.learn import data, mining

    v = data.prepare_dataset(data.open_dataset(SynthDataset("A", 1, length=16, seed=0)), 0,
                             data.PrepConfig(96, 16, 2, 2, (4, 3)), cache_dir)[0]
    c = int(v.count[0])
    ignore = np.arange(10, c, 2)
    lab = mining.FrameLabels(np.array([3, 4]), np.array([7]), np.zeros((0, 2), np.int64),
                             np.zeros((0, 2), np.int64), tool_ignore=ignore)
    keep, sub = _subsample(v, 0, lab, c // 2, np.random.default_rng(0))
    assert keep is not None and sub is not None and len(keep) == c // 2
    np.testing.assert_array_equal(keep[sub.tool], [3, 4])
    np.testing.assert_array_equal(keep[sub.target], [7])
    np.testing.assert_array_equal(keep[sub.tool_ignore], np.intersect1d(ignore, keep))


def test_an_ensemble_without_a_cache_dir_prepares_into_the_default_cache(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COVGS_CACHE", str(tmp_path / "default"))
    folders = [write_folder(ds, tmp_path / f"ds{i}") for i, ds in enumerate(_data())]
    cfg = TrainConfig.from_dict({**SMALL, "steps": 1, "ensemble": 2, "ensemble_workers": 1,
                                 "prep_workers": 1})
    train(cfg, folders, tmp_path / "e.pt")
    # the next run (another job, another seed) finds the demonstrations prepared there
    names = sorted(p.name for p in (tmp_path / "default").rglob("ep*.npz"))
    assert names == sorted(2 * [f"ep000{e}_cam0{x}.npz" for e in (0, 1) for x in ("", ".lines")])


def test_label_line_nodes_chooses_the_frames_that_keep_them(cache_dir: str) -> None:
    from covgs_perception.learn import data, mining
    from covgs_perception.learn.train import _FrameRef, _Pool

    videos = data.prepare_dataset(data.open_dataset(SynthDataset("A", 2, length=32, seed=0)), 0,
                                  data.PrepConfig(96, 16, 2, 2, (4, 3)), cache_dir)
    goals = mining.find_goals(videos)
    pools = {m: _Pool(videos, goals=goals, line_nodes=m) for m in ("off", "unlined", "always")}
    lined = unlined = 0
    for ref in pools["off"].refs:
        full = mining.frame_labels(videos[ref.video], ref.t, goals["cam0"], 12.0)
        got = {m: p.labels(_FrameRef(ref.video, ref.t)) for m, p in pools.items()}
        assert all(g is not None for g in got.values())
        assert len(got["off"].tool_line_nodes) == 0
        np.testing.assert_array_equal(got["always"].tool_line_nodes,
                                      full.tool_line_nodes)
        if len(full.tool_lines):
            lined += 1
            assert len(got["unlined"].tool_line_nodes) == 0
        elif len(full.tool_line_nodes):
            unlined += 1
            np.testing.assert_array_equal(
                got["unlined"].tool_line_nodes, full.tool_line_nodes)
    assert lined and unlined, (lined, unlined)  # both kinds of frame were seen


def test_tool_frame_share_draws_tool_labelled_frames_of_every_object(cache_dir: str) -> None:
    from covgs_perception.learn import data, mining
    from covgs_perception.learn.train import _draw_refs, _Pool

    videos: list[data.PreparedVideo] = []
    for i, h in enumerate("AB"):
        videos += data.prepare_dataset(
            data.open_dataset(SynthDataset(h, 2, length=32, seed=i)), i,
            data.PrepConfig(96, 16, 2, 2, (4, 3)), cache_dir)
    pool = _Pool(videos, goals=mining.find_goals(videos))
    tool = pool.tool_refs()
    assert set(tool) == {"A", "B"}
    for obj, idx in tool.items():  # exactly the frames of that object with a tool label
        for i, ref in enumerate(pool.refs):
            lab = pool.labels(ref)
            assert lab is not None
            has = bool(len(lab.tool) or len(lab.tool_lines) or len(lab.tool_line_nodes))
            mine = videos[ref.video].hammer == obj
            assert (i in set(idx.tolist())) == (has and mine)
    assert sum(len(v) for v in tool.values()) < len(pool.refs)  # some frames have none

    # share 0: the draws of a plain uniform batch, from the same random stream
    cfg = TrainConfig(batch_frames=8)
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    np.testing.assert_array_equal(_draw_refs(pool, cfg, a), b.choice(len(pool.refs), 4, replace=False))
    # share 1: every pair a tool-labelled frame, each object about as often
    cfg = TrainConfig(batch_frames=8, tool_frame_share=1.0)
    rng = np.random.default_rng(0)
    drawn = np.concatenate([_draw_refs(pool, cfg, rng) for _ in range(200)])
    labelled = set(np.concatenate(list(tool.values())).tolist())
    assert len(drawn) == 800 and set(drawn.tolist()) <= labelled
    share_a = np.isin(drawn, tool["A"]).mean()
    assert 0.4 < share_a < 0.6, share_a
    # share 0.5: half of each batch
    cfg = TrainConfig(batch_frames=8, tool_frame_share=0.5)
    assert len(_draw_refs(pool, cfg, rng)) == 4
