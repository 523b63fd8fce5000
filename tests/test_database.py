"""FeatureDatabase: the one lookup of the model's feature database (guidance, model-alone pose, map
hypotheses), its exclusion of near-copies, its storage, and the augmented entries it is built from."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bevdiffloc_core.database import FeatureDatabase, consensus


def _db(n=40, d=8, standardise=False, seed=0):
    rng = np.random.default_rng(seed)
    f = torch.as_tensor(rng.normal(size=(n, d)), dtype=torch.float32)
    poses = np.column_stack([np.arange(n) * 2.0, np.zeros(n), np.zeros(n)])
    ids = np.column_stack([np.zeros(n, int), np.arange(n)])
    return FeatureDatabase(f, poses, ids, standardise=standardise), f


@pytest.mark.parametrize("standardise", [False, True])
def test_query_finds_each_entry_itself_and_excludes_its_neighbouring_frames(standardise):
    db, f = _db(standardise=standardise)
    sims, idx = db.query(f, 3)
    assert torch.equal(idx[:, 0], torch.arange(len(f))) and torch.all(sims[:, 0] > 0.999)
    sims, idx = db.query(f, 3, query_ids=db.ids, exclude=2)
    near = (idx - torch.arange(len(f))[:, None]).abs()
    assert torch.all(near > 2)  # the entry and frames within 2 of it are skipped
    assert sims.shape == (len(f), 3) and torch.all(sims[:, :-1] >= sims[:, 1:])
    with pytest.raises(ValueError, match="width"):
        db.query(torch.zeros(2, 5), 1)


def test_turned_neighbours_add_the_turn_to_the_yaw_and_lookup_takes_the_consensus():
    db, f = _db()
    # the query's turn 2 is entry 7's feature: the scan is entry 7 turned back by 180 degrees
    q = torch.stack([torch.randn(8), torch.randn(8), f[7], torch.randn(8)])[None] * 0.0
    q[0, 2] = f[7]
    q[0, [0, 1, 3]] = -f[7]  # dissimilar
    poses, sims = db.turned_neighbours(q, 2)
    assert poses.shape == (1, 2, 3) and sims[0, 0] > 0.999
    np.testing.assert_allclose(poses[0, 0], [14.0, 0.0, -math.pi], atol=1e-9)
    pose, best = db.lookup(q, k=1)
    np.testing.assert_allclose(pose[0, :2], [14.0, 0.0])
    c, members = consensus(np.array([[0.0, 0.0, 0.1], [2.0, 0.0, -0.1], [50.0, 0.0, 3.0]]))
    np.testing.assert_allclose(c, [1.0, 0.0, 0.0], atol=1e-12)
    assert members.tolist() == [True, True, False]


@pytest.mark.parametrize("standardise", [False, True])
def test_state_round_trip_keeps_the_lookup(standardise):
    db, f = _db(standardise=standardise)
    st = db.state()
    assert st["keys"].dtype == torch.int8
    back = FeatureDatabase.from_state(st)
    (s0, i0), (s1, i1) = db.query(f, 4), back.query(f, 4)
    assert torch.equal(i1[:, 0], i0[:, 0])  # int8 keys: the similarities move by rounding only
    torch.testing.assert_close(s1, s0, atol=0.02, rtol=0)
    np.testing.assert_array_equal(back.ids, db.ids)
    extra, f2 = _db(n=5, seed=1)
    more = db.extend(f2, extra.poses, extra.ids)  # a new drive: compared exactly as the old entries
    assert len(more) == 45 and more.standardise == standardise
    assert torch.equal(more.query(f2, 1)[1][:, 0], torch.arange(40, 45))
    assert torch.equal(more.query(f, 1)[1][:, 0], db.query(f, 1)[1][:, 0])
    with pytest.raises(ValueError, match="rebuild"):
        FeatureDatabase.from_state({"keys": torch.zeros(3, 2)})


def test_a_projected_database_keeps_the_nearest_entries_in_fewer_dimensions():
    rng = np.random.default_rng(0)
    basis = rng.normal(size=(4, 32))  # features that vary in 4 directions of 32 dimensions
    f = torch.as_tensor(rng.normal(size=(200, 4)) @ basis + 0.01 * rng.normal(size=(200, 32)),
                        dtype=torch.float32)
    poses = np.zeros((200, 3))
    full = FeatureDatabase(f, poses, standardise=True)
    small = FeatureDatabase(f, poses, standardise=True, dims=4)
    assert small.key_dim == 4 and small.dim == 32 and small.keys.shape == (200, 4)
    assert torch.equal(small.query(f, 1)[1], full.query(f, 1)[1])
    back = FeatureDatabase.from_state(small.state())
    assert back.key_dim == 4 and torch.equal(back.query(f, 1)[1][:, 0], torch.arange(200))
    with pytest.raises(ValueError, match="dims"):
        FeatureDatabase(f, poses, dims=32)


def test_augmented_encodings_carry_labels_that_match_their_images():
    from bevdiffloc_core.bev import BEVConfig
    from bevdiffloc_core.model import BEVDiffLoc, ModelConfig
    from bevdiffloc_core.train.staged.features import encode_augmented, encode_views

    torch.manual_seed(0)
    cfg = ModelConfig(bev=BEVConfig(half_size=8.0, resolution=0.5, leaf=0.5, saturation=5), cnn_stem=4,
                      cnn_widths=(4, 8), cnn_blocks=(1, 1), pooling="mean", num_rotations=1, name="tiny")
    model = BEVDiffLoc(cfg).eval()
    rng = np.random.default_rng(0)
    imgs = (rng.random((3, 32, 32)) < 0.1).astype(np.float32)
    poses = np.array([[1.0, 2.0, 0.0], [5.0, -1.0, 1.0], [0.0, 0.0, -2.0]])
    f, lab, src = encode_augmented(model, lambda ks: imgs[ks], poses, copies=4, max_shift=0, seed=0,
                                   batch=5)
    assert f.shape == (12, 4 * 2) and list(src) == [0, 1, 2] * 4
    # no shift: a copy is an exact turn of its source, the position label unchanged, the yaw turned
    np.testing.assert_allclose(lab[:, :2], poses[src, :2])
    turns = np.round((poses[src, 2] - lab[:, 2]) / (math.pi / 2)).astype(int) % 4
    rest = poses[src, 2] - lab[:, 2] - turns * math.pi / 2
    np.testing.assert_allclose(np.remainder(rest + 1, 2 * math.pi) - 1, 0.0, atol=1e-9)
    turned = np.stack([np.rot90(imgs[s], t) for s, t in zip(src, turns, strict=True)])
    torch.testing.assert_close(f, encode_views(model, lambda ks: turned[ks], 12, progress=False))
    f2, lab2, _ = encode_augmented(model, lambda ks: imgs[ks], poses, copies=4, max_shift=0, seed=0, batch=5)
    assert torch.equal(f, f2) and np.array_equal(lab, lab2)  # deterministic


def test_lookup_ablation_tool_scores_every_variant(tmp_path, capsys):
    import yaml
    from scenes import TINY_MODEL, line_bags

    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.model import BEVDiffLoc, PoseCodec
    from bevdiffloc_core.train.staged import load_staged_config
    from tools import lookup_ablation

    bags = line_bags(tmp_path / "bags", sequences=2, frames=12)
    d = {"recipe": "staged", "train_bags": bags, "out_dir": str(tmp_path / "run"),
         "cache_dir": str(tmp_path / "cache"), "model": TINY_MODEL, "progress": False,
         "bank": {"tuples_per_anchor": 2, "map_scans": 3, "map_stride": 3, "holdout": 0.5},
         "database": {"copies": 0, "wide_copies": 2, "wide_shift": 6}}  # no copies: the tool takes 15
    (tmp_path / "staged.yaml").write_text(yaml.safe_dump(d))
    torch.manual_seed(0)
    model = BEVDiffLoc(load_staged_config(d).model_config())
    ckpt = save_checkpoint(tmp_path / "enc.pt", model, pose_stats=PoseCodec([0, 0], [5, 5]), map_info={})
    argv = [bags[0], "--config", str(tmp_path / "staged.yaml"), "--checkpoint", str(ckpt), "--every", "3",
            "--cache", str(tmp_path / "abl"), "--no-progress"]
    assert lookup_ablation.main(argv) == 0
    text = capsys.readouterr().out
    assert "4 scans of seq0" in text and "24 real" in text and "408 augmented" in text  # 24 x (15 + 2)
    rows = [line for line in text.splitlines() if line.startswith("| ") and "%" in line]
    assert len(rows) == sum(len(v) < 6 or v[5] < 16 for v in lookup_ablation.VARIANTS)  # D = 16 here
    entries = {r.split(" | ")[0][2:]: int(r.split(" | ")[1].replace(",", "")) for r in rows}
    assert entries["all: real + augmented + wide + bank, 4 turns, consensus, standardised"] - \
        entries["- wide augmented entries"] == 48
    # each scan is a training frame: its own real entry is its top-1 in the raw lookup
    assert "| real + bank, 1 turn, top-1, raw (the lookup the model was shipped with) | " in text
    assert [r for r in rows if r.startswith("| real + bank")][0].split(" | ")[2:4] == ["100.0 %", "0.00 m"]
    assert lookup_ablation.main(argv) == 0  # the training views' encodings are reused
    assert "the training views in 0 s" in capsys.readouterr().out


def _guided_estimator(tmp_path, query_turns=4):
    """A tiny guided model whose database holds 6 training scans of a wall scene, as an Estimator, and
    the scans with their poses."""
    from scenes import wall_scene

    from bevdiffloc_core.bev import BEVConfig
    from bevdiffloc_core.checkpoint import load_checkpoint, save_checkpoint
    from bevdiffloc_core.estimator import Estimator
    from bevdiffloc_core.geometry import se3_from_pose2d
    from bevdiffloc_core.model import BEVDiffLoc, ModelConfig, PoseCodec
    from bevdiffloc_core.train.staged.features import encode_views

    torch.manual_seed(0)
    cfg = ModelConfig(bev=BEVConfig(half_size=12.8, resolution=0.8, leaf=0.8, saturation=5), num_rotations=1,
                      cnn_stem=4, cnn_widths=(4, 8), cnn_blocks=(1, 1), pooling="mean", den_dim=16,
                      den_layers=1,
                      den_heads=2, den_ff=32, den_time_dim=8, guide_k=2, name="tiny")
    model = BEVDiffLoc(cfg).eval()
    world = wall_scene(0, walls=25, extent=30, half_length=3, points=300, height=5)
    poses = np.array([[2.0 * k - 5, 0.5 * k, 0.3 * k] for k in range(6)])
    scans = []
    for x, y, yaw in poses:
        T = se3_from_pose2d(x, y, yaw, 1.0)
        p = (world - T[:3, 3]) @ T[:3, :3]
        scans.append(p[np.abs(p[:, :2]).max(1) < 12].astype(np.float32))
    images = np.stack([cfg.bev.image(s) for s in scans])
    codec = PoseCodec([0.0, 0.0], [5.0, 5.0])
    model.set_database(FeatureDatabase(encode_views(model, lambda ks: images[ks], 6, progress=False), poses,
                                       np.column_stack([np.zeros(6, int), np.arange(6)])), codec)
    path = save_checkpoint(tmp_path / "g.pt", model, pose_stats=codec, map_info={})
    m, meta = load_checkpoint(path)
    return Estimator(m, meta, threads=1, thread_policy="fixed", query_turns=query_turns), scans, poses


def test_lookup_pose_of_a_training_scan_is_its_own_and_turns_find_a_turned_scan(tmp_path):
    est, scans, poses = _guided_estimator(tmp_path)
    codes = est.code_batch(scans)
    assert codes[0].poses.shape == (6, 3) and codes[0].turns.shape[0] == 4  # K = 8, clipped to the 6 entries
    for code, p in zip(codes, poses, strict=True):
        assert code.sims[0] > 0.99
        np.testing.assert_allclose(code.poses[0], p, atol=1e-6)  # the scan itself, first
    # a scan turned by -90 degrees about z: its turn 1 is the training scan, found with the yaw turned
    c, s = 0.0, -1.0
    turned = scans[2] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32).T
    code = est.code(turned)
    assert code.sims[0] > 0.99
    np.testing.assert_allclose(code.poses[0, :2], poses[2, :2], atol=1e-6)
    assert abs(math.remainder(code.poses[0, 2] - (poses[2, 2] + math.pi / 2), 2 * math.pi)) < 1e-6
    e = est.lookup(code)
    assert e.samples.shape == (6, 3) and 0 < e.confidence <= 1
    assert np.all(np.linalg.eigvalsh(e.covariance) > 0)
    with pytest.raises(ValueError, match="query_turns"):
        type(est)(est.model, est.meta, query_turns=2)


def test_the_localizer_looks_each_scan_up_once_and_poses_by_lookup_or_denoiser(tmp_path):
    from bevdiffloc_core.bags import Frame
    from bevdiffloc_core.localizer import Localizer
    from bevdiffloc_core.params import LocalizerParams

    est, scans, poses = _guided_estimator(tmp_path)
    calls = []
    query = est.database.query
    est.database.query = lambda f, k, *a, **kw: (calls.append(tuple(f.shape)), query(f, k, *a, **kw))[1]
    frames = [Frame(stamp_ns=10**9 + k * 10**8, points=scans[k % 6], pose=None, frame_id="lidar", index=k)
              for k in range(12)]
    look = Localizer(est, LocalizerParams(model_pose="lookup", tuple_spacing_frames=1, map="none"))
    res = [look.feed(f) for f in frames]
    assert len(calls) == 12  # one query per scan (its 4 turns at once), none per tuple
    for r, f in zip(res[2:], frames[2:], strict=True):
        assert r.ok and r.estimate.x == pytest.approx(est.lookup(est.code(f.points)).x)
    calls.clear()
    den = Localizer(est, LocalizerParams(model_pose="denoiser", tuple_spacing_frames=1, map="none", steps=3,
                                         num_samples=4))
    out = [den.feed(f) for f in frames]
    assert len(calls) == 12 and all(r.ok for r in out[2:])
    # the denoiser was guided by the neighbours kept with each frame: the same tuple, looked up anew,
    # gives the same pose
    codes = [est.code(f.points) for f in frames[9:12]]
    ref = est.localize(torch.stack([c.feature for c in codes]), num_samples=4, steps=3, seed=0,
                       neighbours=tuple(g[0] for g in est.guide_of([codes])))
    assert out[11].estimate.x == pytest.approx(ref.x) and out[11].estimate.yaw == pytest.approx(ref.yaw)
    # the default, fused: the same denoiser estimate fused with the newest scan's nearest entries
    calls.clear()
    fus = Localizer(est, LocalizerParams(tuple_spacing_frames=1, map="none", steps=3, num_samples=4))
    assert fus.params.model_pose == "fused"
    got = [fus.feed(f) for f in frames]
    assert len(calls) == 12 and all(r.ok for r in got[2:])
    want = est.fuse(ref, codes[-1])
    assert got[11].estimate.x == pytest.approx(want.x) and got[11].estimate.yaw == pytest.approx(want.yaw)
    np.testing.assert_allclose(got[11].estimate.samples, ref.samples)  # the denoiser's samples kept


def test_lookup_pose_is_refused_up_front_for_a_checkpoint_without_a_database(tmp_path):
    from bevdiffloc_core.bev import BEVConfig
    from bevdiffloc_core.checkpoint import load_checkpoint, save_checkpoint
    from bevdiffloc_core.estimator import Estimator
    from bevdiffloc_core.localizer import Localizer
    from bevdiffloc_core.model import BEVDiffLoc, ModelConfig, PoseCodec
    from bevdiffloc_core.params import LocalizerParams, ParamError

    cfg = ModelConfig(bev=BEVConfig(half_size=8.0, resolution=0.5, leaf=0.5, saturation=5), cnn_stem=4,
                      cnn_widths=(4, 8), cnn_blocks=(1, 1), vit_dim=16, vit_depth=1, vit_heads=2, den_dim=16,
                      den_layers=1, den_heads=2, den_ff=32, den_time_dim=8, name="tiny")
    path = save_checkpoint(tmp_path / "plain.pt", BEVDiffLoc(cfg), pose_stats=PoseCodec([0, 0], [1, 1]),
                           map_info={})
    est = Estimator(*load_checkpoint(path), threads=1)
    with pytest.raises(ParamError, match="plain.pt has none"):
        Localizer(est, LocalizerParams(model_pose="lookup", map="none"))
    loc = Localizer(est, LocalizerParams(map="none"))
    with pytest.raises(ParamError, match="model_pose"):
        loc.set_params(LocalizerParams(model_pose="lookup", map="none"))
    assert loc.params.model_pose == "fused"  # nothing changed
    # the default fused pose needs entries to fuse: without a database it is the denoiser's own
    from bevdiffloc_core.bags import Frame

    rng = np.random.default_rng(3)
    frames = [Frame(stamp_ns=10**9 + k * 10**8, points=rng.uniform(-6, 6, (300, 3)).astype(np.float32),
                    pose=None, frame_id="lidar", index=k) for k in range(3)]
    fused = Localizer(est, LocalizerParams(map="none", tuple_spacing_frames=1, steps=2, num_samples=4))
    plain = Localizer(est, LocalizerParams(map="none", tuple_spacing_frames=1, steps=2, num_samples=4,
                                           model_pose="denoiser"))
    a, b = [fused.feed(f) for f in frames][-1], [plain.feed(f) for f in frames][-1]
    assert a.ok and b.ok and np.allclose(a.pose, b.pose)


def test_coarse_search_finds_the_exact_neighbours_and_stays_exact_where_it_must():
    rng = np.random.default_rng(1)
    # features with a low-dimensional structure (like F_P): 6 strong directions, weak noise
    basis = rng.normal(size=(6, 48))
    f = torch.as_tensor(rng.normal(size=(3000, 6)) @ basis + 0.05 * rng.normal(size=(3000, 48)),
                        dtype=torch.float32)
    db = FeatureDatabase(f, np.zeros((3000, 3)), np.column_stack([np.zeros(3000, int), np.arange(3000)]))
    q = f[:50] + 0.05 * torch.as_tensor(rng.normal(size=(50, 48)), dtype=torch.float32)
    ref_s, ref_i = db.query(q, 10)
    assert not db.coarse and db.use_coarse(dims=8, candidates=200) is db and db.coarse
    s, i = db.query(q, 10)
    recall = np.mean([len(set(a.tolist()) & set(b.tolist())) / 10 for a, b in zip(i, ref_i, strict=True)])
    assert recall > 0.98
    same = (i == ref_i).all(dim=1)
    torch.testing.assert_close(s[same], ref_s[same])  # where both agree, the similarities are the exact ones
    # exclusion (training queries) and k beyond the candidates stay exact
    ex = db.query(q, 5, query_ids=db.ids[:50], exclude=2)
    db.use_coarse(0)
    assert not db.coarse
    ex_ref = db.query(q, 5, query_ids=db.ids[:50], exclude=2)
    assert torch.equal(ex[1], ex_ref[1])
    db.use_coarse(dims=8, candidates=200)
    assert torch.equal(db.query(q, 300)[1], FeatureDatabase(f, np.zeros((3000, 3))).query(q, 300)[1])
    # a database too small for two passes searches exactly
    small, sf = _db(n=40, d=8)
    assert not small.use_coarse(dims=4, candidates=64).coarse


def test_a_checkpoints_database_holds_int8_keys_and_answers_as_with_float_ones():
    rng = np.random.default_rng(2)
    basis = rng.normal(size=(6, 48))
    f = torch.as_tensor(rng.normal(size=(3000, 6)) @ basis + 0.05 * rng.normal(size=(3000, 48)),
                        dtype=torch.float32)
    state = FeatureDatabase(f, rng.normal(size=(3000, 3)), standardise=True).state()
    ref, db = FeatureDatabase.from_state(state), FeatureDatabase.from_state(state)
    assert torch.equal(ref.keys, F.normalize(state["keys"].float(), dim=1))  # what from_state always gave
    q = f[:64] + 0.05 * torch.as_tensor(rng.normal(size=(64, 48)), dtype=torch.float32)
    for d in (ref, db):
        d.use_coarse(dims=8, candidates=200)
    assert db.quantised() is db and db._keys is None and db.key_dim == 48
    for k in (1, 10, 150):
        a, b = ref.query(q, k), db.query(q, k)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert db._keys is None  # the two passes read only the candidates' rows
    # an exact search (exclusion) makes every key float again, to the same values
    ex = db.query(q, 5, query_ids=np.zeros((64, 2), int), exclude=0)
    assert torch.equal(db.keys, ref.keys)
    assert torch.equal(ex[1], ref.query(q, 5, query_ids=np.zeros((64, 2), int), exclude=0)[1])
    # float keys only (the exact search and the inverted file read them all): the int8 ones go
    assert db.quantised(False)._q8 is None and torch.equal(db.keys, ref.keys)
    assert db.quantised()._keys is not None  # nothing left to hold them as int8
    # a database built in memory has no int8 form: it keeps its keys
    mem = FeatureDatabase(f, np.zeros((3000, 3)))
    assert mem.quantised()._keys is not None


def test_a_checkpoints_int8_keys_are_written_back_as_read():
    rng = np.random.default_rng(4)
    keys = F.normalize(torch.as_tensor(rng.normal(size=(500, 128)), dtype=torch.float32), dim=1)
    db = FeatureDatabase(keys, rng.normal(size=(500, 3)), unit_keys=True)
    q8 = db.state()["keys"]
    assert q8.dtype == torch.int8 and torch.equal(q8, torch.round(keys * 127).to(torch.int8))
    # keys stored at another scale (each row to its largest component) are read unit-norm and kept so
    rows = torch.round(keys / keys.abs().amax(1, keepdim=True) * 127).to(torch.int8)
    read = FeatureDatabase.from_state(dict(db.state(), keys=rows))
    torch.testing.assert_close(read.keys, F.normalize(rows.float(), dim=1))
    assert torch.equal(read.state()["keys"], rows)
    again = read.like(read.keys, read.poses, read.ids, read.kinds).state()["keys"]  # a new database
    assert torch.equal(again, torch.round(read.keys * 127).to(torch.int8))


def test_a_scan_turned_between_the_90_degree_turns_finds_its_place_when_turned_back(tmp_path):
    """Estimator.headed_hypotheses: a training scan seen from a heading 30° away (its cloud turned by
    -30° about z) is queried turned by +30°, so its nearest entry is that training scan, and the pose
    it gives carries the scan's own heading (the entry's yaw + 30°); each angle gives k entries per turn."""
    est, scans, poses = _guided_estimator(tmp_path)
    from bevdiffloc_core.train.augment import rotate_scan

    a = math.radians(30.0)
    seen = rotate_scan(scans[3], None, -a)[0]  # the same place, from a sensor turned by +30°
    hyps = est.headed_hypotheses(seen, (30.0, -30.0), 2)
    assert hyps.shape == (2 * 4 * 2, 3)  # 2 angles x 4 turns x k
    np.testing.assert_allclose(hyps[0, :2], poses[3, :2], atol=1e-6)
    assert abs(math.remainder(hyps[0, 2] - (poses[3, 2] + a), 2 * math.pi)) < 1e-6
    assert est.headed_hypotheses(seen, (), 2) is None and est.headed_hypotheses(None, (30.0,), 2) is None
    assert est.headed_hypotheses(np.zeros((0, 3), np.float32), (30.0,), 2) is None
    est1, _, _ = _guided_estimator(tmp_path, query_turns=1)
    assert est1.headed_hypotheses(seen, (30.0,), 2).shape == (2, 3)  # the angle alone, no turns
