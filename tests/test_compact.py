"""A database that stays small: thinning by pose cell, keys projected onto principal axes, float16
weights, the compact_checkpoint tool that applies all three to a trained model, and the inverted
file that keeps a large database's query cost flat."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevdiffloc_core.database import FeatureDatabase

torch.set_num_threads(1)


def _line_db(n=24, d=16, seed=0):
    """Entries along a street, 0.5 m apart, each once at yaw 0 and once at yaw 0.02 rad (one yaw cell),
    then the same positions turned by 90 degrees (another yaw cell); real kind first."""
    rng = np.random.default_rng(seed)
    x = np.repeat(np.arange(n) * 0.5, 2)
    yaw = np.tile([0.0, 0.02], n)
    poses = np.concatenate([np.column_stack([x, np.zeros(2 * n), yaw]),
                            np.column_stack([x, np.zeros(2 * n), yaw + math.pi / 2])])
    m = len(poses)
    kinds = np.concatenate([np.zeros(2 * n, np.uint8), np.ones(2 * n, np.uint8)])
    ids = np.column_stack([np.zeros(m, int), np.arange(m)])
    return FeatureDatabase(torch.as_tensor(rng.normal(size=(m, d)), dtype=torch.float32), poses, ids, kinds)


def test_thinning_keeps_the_first_entry_of_each_pose_cell():
    db = _line_db()
    assert db.thinned(0) is db
    thin = db.thinned(1.0, yaw_deg=10)
    # 24 positions over 12 m -> 12 one-metre cells, x 2 yaw cells; the two yaws 0.02 rad apart share one
    assert len(thin) == 24 and thin.counts() == {"real": 12, "augmented": 12, "bank": 0}
    cells = {(math.floor(x), round(y / (math.pi / 2))) for x, _, y in thin.poses}
    assert len(cells) == 24
    # the first entry of each cell, in the database's order: even positions at yaw 0
    kept = thin.ids[:, 1]
    assert np.all(np.diff(kept) > 0) and np.all(kept[:12] == np.arange(0, 48, 4))
    torch.testing.assert_close(thin.keys, db.keys[torch.as_tensor(kept)])
    assert torch.equal(thin.query(db.keys[kept] * 3.0, 1)[1][:, 0], torch.arange(24))
    with pytest.raises(ValueError, match="yaw"):
        db.thinned(1.0, yaw_deg=0)


def test_projected_keys_search_like_the_full_ones_where_the_features_are_low_dimensional():
    rng = np.random.default_rng(2)
    f = rng.normal(size=(400, 5)) @ rng.normal(size=(5, 40)) + 0.01 * rng.normal(size=(400, 40))
    f = torch.as_tensor(f, dtype=torch.float32)
    db = FeatureDatabase(f, np.zeros((400, 3)))
    small = db.projected(8)
    assert small.key_dim == 8 and small.dim == 40 and small.projected(4) is small and db.projected(0) is db
    q = f[:60] + 0.01 * torch.as_tensor(rng.normal(size=(60, 40)), dtype=torch.float32)
    (_, ref), (_, got) = db.query(q, 5), small.query(q, 5)
    assert np.mean([len(set(a.tolist()) & set(b.tolist())) / 5 for a, b in zip(ref, got, strict=True)]) > 0.95
    # a query is projected as the keys were: an entry's own feature finds it, at any scale
    assert torch.equal(small.query(f * 7.0, 1)[1][:, 0], torch.arange(400))
    back = FeatureDatabase.from_state(small.state())
    assert back.dim == 40 and back.key_dim == 8 and back.state()["poses"].dtype == torch.float32
    assert torch.equal(back.query(f, 1)[1][:, 0], torch.arange(400))
    assert small.nbytes() == 400 * (8 + 21)
    with pytest.raises(ValueError, match="dims"):
        db.projected(40)


def _checkpoint(tmp_path, with_map=True):
    """A tiny guided model with a 96-entry database, saved (with a map file beside it)."""
    from bevdiffloc_core.bev import BEVConfig
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.mapping.pointmap import map_path_for
    from bevdiffloc_core.model import BEVDiffLoc, ModelConfig, PoseCodec

    torch.manual_seed(0)
    cfg = ModelConfig(bev=BEVConfig(half_size=12.8, resolution=0.8, leaf=0.8, saturation=5), num_rotations=1,
                      cnn_stem=4, cnn_widths=(4, 8), cnn_blocks=(1, 1), pooling="mean", den_dim=16,
                      den_layers=1, den_heads=2, den_ff=32, den_time_dim=8, guide_k=2, name="tiny")
    model = BEVDiffLoc(cfg).eval()
    db = _line_db(d=cfg.feature_dim)
    model.set_database(db, PoseCodec([0.0, 0.0], [5.0, 5.0]))
    path = save_checkpoint(tmp_path / "full.pt", model, pose_stats=PoseCodec([0.0, 0.0], [5.0, 5.0]),
                           map_info={}, train_info={"steps": 3})
    if with_map:
        map_path_for(path).write_bytes(b"map")
    return model, path


def test_float16_weights_load_into_the_float32_model(tmp_path):
    from bevdiffloc_core.checkpoint import load_checkpoint, save_checkpoint
    from bevdiffloc_core.model import PoseCodec

    model, full = _checkpoint(tmp_path, with_map=False)
    half = save_checkpoint(tmp_path / "half.pt", model, pose_stats=PoseCodec([0.0, 0.0], [5.0, 5.0]),
                           map_info={}, weights="float16")
    stored = torch.load(half, weights_only=True)["state_dict"]
    assert all(v.dtype == torch.float16 for v in stored.values() if v.is_floating_point())
    back, _ = load_checkpoint(half)
    for (name, p), q in zip(model.state_dict().items(), back.state_dict().values(), strict=True):
        assert q.dtype == p.dtype, name
        if p.is_floating_point():
            torch.testing.assert_close(q, p.half().float(), atol=0, rtol=0)


def test_int8_weights_load_within_half_a_step_of_each_row_and_refuse_damage(tmp_path):
    from bevdiffloc_core.checkpoint import (
        INT8_FORMAT_VERSION,
        INT8_MIN_ELEMENTS,
        CheckpointError,
        load_checkpoint,
        save_checkpoint,
    )
    from bevdiffloc_core.model import PoseCodec

    model, _ = _checkpoint(tmp_path, with_map=False)
    path = save_checkpoint(tmp_path / "int8.pt", model, pose_stats=PoseCodec([0.0, 0.0], [5.0, 5.0]),
                           map_info={}, weights="int8")
    obj = torch.load(path, weights_only=True)
    assert obj["format_version"] == INT8_FORMAT_VERSION and obj["int8_scales"]
    back, _ = load_checkpoint(path)
    quantised = 0
    for (name, p), q in zip(model.state_dict().items(), back.state_dict().values(), strict=True):
        assert q.dtype == p.dtype, name
        if not p.is_floating_point():
            assert torch.equal(p, q), name
        elif name in obj["int8_scales"]:
            quantised += 1
            assert obj["state_dict"][name].dtype == torch.int8 and p.numel() >= INT8_MIN_ELEMENTS
            rows = p.reshape(p.shape[0], -1)
            step = rows.abs().amax(dim=1, keepdim=True) / 127.0
            assert bool(((q.reshape(rows.shape) - rows).abs() <= step / 2 + 1e-7).all()), name
        else:
            torch.testing.assert_close(q, p.half().float(), atol=0, rtol=0)  # biases, norms: float16
    assert quantised > 0
    name = next(iter(obj["int8_scales"]))
    obj["int8_scales"][name] = obj["int8_scales"][name][:-1]
    torch.save(obj, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="does not match its scales"):
        load_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="weights 'int4'"):
        save_checkpoint(tmp_path / "x.pt", model, pose_stats=PoseCodec([0.0, 0.0], [5.0, 5.0]), map_info={},
                        weights="int4")


def test_compact_checkpoint_thins_projects_and_keeps_the_map(tmp_path, capsys):
    from bevdiffloc_core.checkpoint import load_checkpoint
    from bevdiffloc_core.cli import compact_checkpoint
    from bevdiffloc_core.mapping.pointmap import map_path_for

    _, full = _checkpoint(tmp_path)
    out = tmp_path / "small" / "model.pt"
    assert compact_checkpoint.main([str(full), str(out), "--cell", "1.0", "--dims", "4"]) == 0
    text = capsys.readouterr().out
    assert "96 -> 24 entries (12 real, 12 augmented)" in text and "keys of 4" in text
    assert map_path_for(out).read_bytes() == b"map"
    model, meta = load_checkpoint(out)
    db = model.database
    assert len(db) == 24 and db.key_dim == 4 and db.dim == model.config.feature_dim
    assert meta["train_info"]["steps"] == 3
    assert meta["train_info"]["compact"] == {"cell_m": 1.0, "yaw_deg": 10.0, "dims": 4, "entries_before": 96,
                                             "entries": 24, "weights": "int8", "key_bits": 5}
    assert out.stat().st_size < full.stat().st_size
    assert db.key_bits == 5  # the defaults: int8 weights, keys packed in 5 bits
    f16 = tmp_path / "f16.pt"
    assert compact_checkpoint.main([str(full), str(f16), "--cell", "1.0", "--dims", "4", "--weights",
                                    "float16", "--key-bits", "8"]) == 0
    assert "in 8 bits" in capsys.readouterr().out
    small16, meta16 = load_checkpoint(f16)
    assert meta16["train_info"]["compact"]["weights"] == "float16" and small16.database.key_bits == 8
    assert small16.database.state()["keys"].dtype == torch.int8
    # the model still guides its denoiser with the smaller database
    feats = torch.randn(3, model.config.feature_dim)
    sims, idx = model.retrieve(feats)
    assert idx.shape == (3, model.config.guide_k) and int(idx.max()) < 24


def test_compact_checkpoint_refuses_bad_input(tmp_path, capsys):
    from bevdiffloc_core.checkpoint import save_checkpoint
    from bevdiffloc_core.cli import compact_checkpoint
    from bevdiffloc_core.model import BEVDiffLoc, PoseCodec

    _, full = _checkpoint(tmp_path)
    assert compact_checkpoint.main([str(full), str(tmp_path / "o.pt"), "--yaw", "0"]) == 2
    assert "--yaw" in capsys.readouterr().err
    assert compact_checkpoint.main([str(full), str(tmp_path / "o.pt"), "--dims", "999"]) == 2
    err = capsys.readouterr().err
    assert "--dims 999" in err and "full.pt" in err and "0 to keep them" in err
    assert compact_checkpoint.main([str(tmp_path / "missing.pt"), str(tmp_path / "o.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
    from test_checkpoint import tiny_config

    plain = save_checkpoint(tmp_path / "plain.pt", BEVDiffLoc(tiny_config()).eval(),
                            pose_stats=PoseCodec([0.0, 0.0], [1.0, 1.0]), map_info={})
    assert compact_checkpoint.main([str(plain), str(tmp_path / "o.pt")]) == 2
    assert "no feature database" in capsys.readouterr().err
    assert not (tmp_path / "o.pt").exists()


def test_the_inverted_file_finds_the_exact_neighbours_and_stays_exact_where_it_must():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(3000, 6)) @ rng.normal(size=(6, 32)) + 0.05 * rng.normal(size=(3000, 32))
    f = torch.as_tensor(f, dtype=torch.float32)
    ids = np.column_stack([np.zeros(3000, int), np.arange(3000)])
    db = FeatureDatabase(f, np.zeros((3000, 3)), ids)
    q = f[:80] + 0.05 * torch.as_tensor(rng.normal(size=(80, 32)), dtype=torch.float32)
    ref_s, ref_i = db.query(q, 24)
    assert not db.indexed and db.use_index(cell_size=100, probes=8) is db and db.indexed
    s, i = db.query(q.reshape(8, 10, 32), 24)  # any leading shape, as the exact search
    assert s.shape == (8, 10, 24) and i.dtype == torch.long
    s, i = s.reshape(80, 24), i.reshape(80, 24)
    recall = np.mean([len(set(a.tolist()) & set(b.tolist())) / 24 for a, b in zip(i, ref_i, strict=True)])
    assert recall > 0.97
    assert torch.all(s[:, :-1] >= s[:, 1:] - 1e-6)
    same = (i == ref_i).all(dim=1)
    # the cells hold float16 keys: a unit vector's inner product to within 2^-11
    torch.testing.assert_close(s[same], ref_s[same], atol=5e-4, rtol=0)
    # the same index every time it is built
    again = FeatureDatabase(f, np.zeros((3000, 3)), ids).use_index(cell_size=100, probes=8)
    assert torch.equal(again.query(q, 24)[1], i)
    # exclusion (training queries), and k beyond what the cells read hold, stay exact; coarse replaces it
    plain = FeatureDatabase(f, np.zeros((3000, 3)), ids)
    assert torch.equal(db.query(q, 5, query_ids=ids[:80], exclude=2)[1],
                       plain.query(q, 5, query_ids=ids[:80], exclude=2)[1])
    assert torch.equal(db.query(q, 2000)[1], plain.query(q, 2000)[1])
    assert not db.use_coarse(dims=8, candidates=200).indexed and db.coarse
    assert not db.use_index(0).indexed


def test_the_estimator_searches_the_inverted_file_when_asked(tmp_path):
    from test_database import _guided_estimator

    from bevdiffloc_core.estimator import Estimator

    est, scans, poses = _guided_estimator(tmp_path)
    assert not est.database.indexed
    ivf = Estimator(est.model, est.meta, threads=1, thread_policy="fixed", database_search="ivf")
    assert ivf.database.indexed
    code = ivf.code_batch([scans[2]])[0]  # 6 entries, one cell: the exact neighbours
    assert ivf.database.query(code.feature[None], 1)[1][0, 0] == 2
    with pytest.raises(ValueError, match="database_search"):
        Estimator(est.model, est.meta, threads=1, thread_policy="fixed", database_search="hnsw")


def test_compact_sweep_scores_each_variant(tmp_path, capsys):
    from scenes import TINY_MODEL, line_bags

    from bevdiffloc_core.bev import BEVConfig
    from bevdiffloc_core.checkpoint import load_checkpoint, save_checkpoint
    from bevdiffloc_core.model import BEVDiffLoc, PoseCodec, get_preset
    from tools import compact_sweep
    from tools.lookup_ablation import encode_scans, score

    bags = line_bags(tmp_path / "bags", sequences=1, frames=12)
    torch.manual_seed(0)
    cfg = get_preset("small", **{k: v for k, v in TINY_MODEL.items() if k != "bev"}).replace(
        bev=BEVConfig(**TINY_MODEL["bev"]))
    model = BEVDiffLoc(cfg).eval()
    feats, gts, idx = encode_scans(model, bags, every=1)
    db = FeatureDatabase(feats.reshape(-1, feats.shape[-1]), np.repeat(gts, 4, axis=0),
                         np.repeat(idx, 4, axis=0))
    db.poses[:, 2] -= np.tile(np.arange(4) * math.pi / 2, len(gts))  # turn r: the scan turned by r x 90°
    codec = PoseCodec([0.0, 0.0], [5.0, 5.0])
    model.set_database(db, codec)
    ckpt = save_checkpoint(tmp_path / "m.pt", model, pose_stats=codec, map_info={})
    assert compact_sweep.main([bags[0], "--checkpoint", str(ckpt), "--every", "1",
                               "--variant", "0:10:0", "--variant", "1000:10:4", "--variant", "0:10:0:4"]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines() if r.startswith("| ") and "cell" not in r]
    assert len(rows) == 3
    # each row is the variant's own lookup, scored: the full database first, then 1 km cells on 4 axes,
    # then the full database with its keys in 4 bits
    saved = load_checkpoint(ckpt)[0].database  # int8 keys, as the tool reads them
    stored = FeatureDatabase.from_state(saved.thinned(1000, 10).projected(4).state())
    packed = FeatureDatabase.from_state(saved.with_key_bits(4).state())
    assert packed.key_bits == 4 and not torch.equal(packed.keys, saved.keys)
    for row, small, bits in zip(rows, (saved, stored, packed), (8, 8, 4), strict=True):
        sr = score(small.lookup(feats)[0], gts)["sr"]
        assert row.split(" | ")[1:4] == [str(small.key_dim), str(bits), f"{len(small):,}"]
        assert f"| {sr:.1f} % |" in row
    assert rows[0].startswith(f"| none | {model.config.feature_dim} | 8 | 48 |")
    assert rows[1].startswith("| 1000 m x 10° | 4 | 8 |")


@pytest.mark.parametrize("dim", [13, 64])
def test_keys_packed_in_fewer_bits_read_back_within_their_step_and_are_written_back_as_read(dim):
    import torch.nn.functional as F

    from bevdiffloc_core.keycodec import pack_keys, unpack_keys

    rng = np.random.default_rng(5)
    spread = np.geomspace(1.0, 0.1, dim)  # principal axes: the spread falls tenfold
    keys = F.normalize(torch.as_tensor(rng.normal(size=(300, dim)) * spread, dtype=torch.float32), dim=1)
    errs = []
    for bits in (4, 5, 6, 7, 8):
        st = pack_keys(keys, bits)
        assert st["packed"].dtype == torch.uint8 and st["packed"].shape == (300, -(-dim // 8) * bits)
        back = unpack_keys(st)
        assert back.shape == keys.shape and torch.allclose(back.norm(dim=1), torch.ones(300))
        errs.append(float((back - keys).abs().max()))
        # each component within half a step of its row's own scale (x the dimension's scale), after the norm
        x = keys / st["scale"]
        step = x.abs().amax(1, keepdim=True) / (2 ** (bits - 1) - 1)
        raw = torch.round(x / step) * step * st["scale"]
        torch.testing.assert_close(back, F.normalize(raw, dim=1))
    assert all(a > b for a, b in zip(errs, errs[1:], strict=False))  # more bits, smaller error
    db = FeatureDatabase(keys, rng.normal(size=(300, 3)), unit_keys=True).with_key_bits(5)
    state = db.state()
    assert state["key_bits"] == 5 and state["keys"].dtype == torch.uint8
    assert db.nbytes() == 300 * (-(-dim // 8) * 5 + 21)
    read = FeatureDatabase.from_state(state)
    assert read.key_bits == 5 and read.key_dim == dim
    torch.testing.assert_close(read.keys, unpack_keys(pack_keys(keys, 5)))
    assert torch.equal(read.state()["keys"], state["keys"])  # written back byte for byte
    assert torch.equal(read.query(read.keys * 2.0, 1)[1][:, 0], torch.arange(300))
    # held as int8 levels (a byte a component) for the two-pass search: the same rows, the same answers
    floats = read.keys.clone()
    read.use_coarse(dims=4, candidates=100)
    exact = read.query(floats[:20] + 0.01, 5)
    assert read.quantised() is read and read._keys is None and read._q8.dtype == torch.int8
    assert torch.equal(read._rows(torch.arange(300)), floats)
    assert all(torch.equal(a, b) for a, b in zip(read.query(floats[:20] + 0.01, 5), exact, strict=True))
    # a database made from it (thinned, extended by a drive) is stored as it is; a projected one as int8
    assert read.thinned(0.5).key_bits == 5 and read.extend(keys[:3], np.zeros((3, 3))).key_bits == 5
    assert read.with_key_bits(8).state()["keys"].dtype == torch.int8
    with pytest.raises(ValueError, match="bits"):
        db.with_key_bits(3)
    bad = dict(state, keys=state["keys"][:, :-1])
    with pytest.raises(ValueError, match="not a feature database"):
        FeatureDatabase.from_state(bad)

