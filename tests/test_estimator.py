"""Estimator: pose code, densest-cluster pose, covariance, features, determinism, bounds, errors."""

import subprocess
import sys

import numpy as np
import pytest
import torch

import bevdiffloc_core
from bevdiffloc_core import estimator as est_mod
from bevdiffloc_core.bev import BEVConfig
from bevdiffloc_core.checkpoint import CheckpointError, save_checkpoint
from bevdiffloc_core.estimator import Estimator, PoseEstimate, cluster_pose
from bevdiffloc_core.geometry import angle_diff
from bevdiffloc_core.model import BEVDiffLoc, ModelConfig, PoseCodec
from bevdiffloc_core.params import LocalizerParams

torch.set_num_threads(1)


def tiny_model() -> BEVDiffLoc:
    torch.manual_seed(0)
    cfg = ModelConfig(bev=BEVConfig(half_size=8.0, resolution=0.5, leaf=0.5, saturation=5), cnn_stem=4,
                      cnn_widths=(4, 8), cnn_blocks=(1, 1), vit_dim=16, vit_depth=1, vit_heads=2,
                      den_dim=32, den_layers=1, den_heads=2, den_ff=64, den_time_dim=16, name="tiny")
    return BEVDiffLoc(cfg).eval()


@pytest.fixture(scope="module")
def est(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, tiny_model(), pose_stats=PoseCodec([100.0, 50.0], [20.0, 10.0]),
                    map_info={"frame_id": "map", "origin": [0, 0, 0], "bounds": [60.0, 20.0, 140.0, 80.0]})
    return Estimator.from_checkpoint(path, threads=1)


def scan(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = 800
    wall_a = np.c_[rng.uniform(-7, 7, n), np.full(n, 3.0), rng.uniform(0, 3, n)]
    wall_b = np.c_[np.full(n, -4.0 + seed), rng.uniform(-7, 7, n), rng.uniform(0, 3, n)]
    walls = np.concatenate([wall_a, wall_b])
    return walls.astype(np.float32)


def test_pose_code_round_trip_and_continuity_across_the_wrap():
    codec = PoseCodec([100.0, -20.0], [15.0, 5.0])
    poses = np.array([[110.0, -25.0, np.pi - 1e-3], [90.0, -10.0, -np.pi + 1e-3], [100.0, -20.0, 0.5]])
    code = codec.encode(poses)
    np.testing.assert_allclose(code[2], [0.0, 0.0, np.cos(0.5), np.sin(0.5)], atol=1e-12)
    back = codec.decode(code)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-9)
    np.testing.assert_allclose(angle_diff(back[:, 2], poses[:, 2]), 0.0, atol=1e-9)
    assert np.linalg.norm(code[0, 2:] - code[1, 2:]) < 3e-3  # +-pi are neighbours in code space
    t = codec.encode(torch.as_tensor(poses))
    np.testing.assert_allclose(t.numpy(), code, atol=1e-12)
    np.testing.assert_allclose(codec.decode(t).numpy(), back, atol=1e-12)
    with pytest.raises(ValueError, match="std_xy > 0"):
        PoseCodec([0, 0], [1, 0])


def test_cluster_pose_picks_the_densest_mode():
    rng = np.random.default_rng(0)
    a = np.c_[rng.normal(10, 0.2, 5), rng.normal(5, 0.2, 5), rng.normal(0.3, 0.02, 5)]
    b = np.c_[rng.normal(-10, 0.2, 3), rng.normal(5, 0.2, 3), rng.normal(0.3, 0.02, 3)]
    pose, members = cluster_pose(np.r_[b, a])
    assert members.tolist() == [False] * 3 + [True] * 5
    np.testing.assert_allclose(pose[:2], a[:, :2].mean(0), atol=1e-12)


def test_cluster_pose_weights_count_and_weigh_in_the_mean():
    a = np.array([[0.0, 0.0, 0.1], [0.2, 0.0, 0.1], [0.4, 0.0, 0.1]])  # three light samples
    b = np.array([[10.0, 0.0, 0.2], [11.0, 0.0, 0.2]])  # two heavy ones
    pose, members = cluster_pose(np.r_[a, b])
    assert members.tolist() == [True] * 3 + [False] * 2  # unweighted: the larger cluster
    pose, members = cluster_pose(np.r_[a, b], weights=[0.5, 0.5, 0.5, 1.0, 3.0])
    assert members.tolist() == [False] * 3 + [True] * 2
    np.testing.assert_allclose(pose, [10.75, 0.0, 0.2], atol=1e-12)  # the weighted mean


def test_fuse_takes_the_mode_of_samples_and_entries(est):
    from bevdiffloc_core.estimator import FUSE_SAMPLE_WEIGHT, LOOKUP_K, FrameCode

    samples = np.tile([[100.0, 50.0, 1.0]], (8, 1))
    den = est._estimate(samples)
    entries = np.array([[101.0, 50.0, 1.0]] * 4 + [[99.0, 52.0, 1.05]] * 2 + [[300.0, 0.0, -2.0]] * 3)
    f = est.fuse(den, FrameCode(torch.zeros(4), poses=entries))
    near = np.r_[samples, entries[:6]]
    w = np.r_[np.full(8, FUSE_SAMPLE_WEIGHT), np.ones(6)]
    np.testing.assert_allclose([f.x, f.y], near[:, :2].T @ w / w.sum(), atol=1e-9)
    # the confidence: the members' share of the weight of the samples and the first LOOKUP_K entries
    assert f.confidence == pytest.approx(w.sum() / (8 * FUSE_SAMPLE_WEIGHT + LOOKUP_K))
    assert np.all(np.linalg.eigvalsh(f.covariance) > 0) and f.covariance[0, 0] > den.covariance[0, 0]
    np.testing.assert_array_equal(f.samples, samples)
    with pytest.raises(ValueError, match="no fused pose"):
        est.fuse(den, FrameCode(torch.zeros(4)))


def test_cluster_yaw_is_circular():
    s = np.array([[0.0, 0.0, np.pi - 0.02], [0.1, 0.0, -np.pi + 0.02], [0.0, 0.1, np.pi - 0.01],
                  [5.0, 5.0, 0.0]])
    pose, members = cluster_pose(s)
    assert members.tolist() == [True, True, True, False]
    assert abs(angle_diff(pose[2], np.pi)) < 0.01


def test_covariance_is_positive_definite_and_finite(est):
    same = np.tile([[100.0, 50.0, 1.0]], (8, 1))
    e = est._estimate(same)
    assert e.confidence == 1.0 and np.all(np.isfinite(e.covariance))
    assert np.all(np.linalg.eigvalsh(e.covariance) > 0)
    spread = np.array([[0.0, 0.0, 3.1], [1.0, 0.0, -3.1], [0.0, 1.0, 3.1], [1.0, 1.0, -3.1]]) + [100, 50, 0]
    e = est._estimate(spread)
    (sxy, _), (fxy, _) = LocalizerParams().model_covariance_scale, LocalizerParams().model_covariance_floor
    np.testing.assert_allclose(e.covariance[0, 0], 0.25 * sxy + fxy ** 2)  # the node's covariance model
    assert e.covariance[2, 2] < 0.01  # yaw deviations on the circle, not 6.2 rad
    with pytest.raises(ValueError, match="non-finite"):
        est._estimate(np.full((4, 3), np.nan))


def test_encode_shapes_and_batch_equals_single(est):
    scans = [scan(0), scan(1), scan(2)]
    single = torch.stack([est.encode_batch([p])[0] for p in scans])
    batch = est.encode_batch(scans)
    assert single.shape == (3, 16) and single.dtype == torch.float32
    torch.testing.assert_close(batch, single, atol=1e-5, rtol=0)
    assert (single[0] - single[1]).abs().max() > 1e-4
    assert est.bev(scans[0]).shape == (32, 32)
    with pytest.raises(ValueError, match="points must be"):
        est.encode(np.zeros((5, 2), np.float32))


def test_localize_is_seeded_and_batch_matches_single(est):
    f = est.encode_batch([scan(0), scan(1), scan(2)])
    a = est.localize(f, num_samples=8, steps=10, seed=4)
    b = est.localize(f, num_samples=8, steps=10, seed=4)
    c = est.localize(f, num_samples=8, steps=10, seed=5)
    assert isinstance(a, PoseEstimate) and a.samples.shape == (8, 3)
    np.testing.assert_array_equal(a.samples, b.samples)
    assert not np.array_equal(a.samples, c.samples)
    assert 0.0 < a.confidence <= 1.0 and a.covariance.shape == (3, 3)
    assert np.all(np.linalg.eigvalsh(a.covariance) > 0)
    two = est.localize_batch(torch.stack([f, f.flip(0)]), num_samples=8, seed=4)
    assert len(two) == 2
    np.testing.assert_allclose(two[0].samples, a.samples, atol=1e-6)
    # every tuple of a batch gets the result it gets alone: batch composition never changes a pose
    g = f.flip(0)
    alone = est.localize(g, num_samples=8, steps=10, seed=4)
    np.testing.assert_allclose(two[1].samples, alone.samples, atol=1e-5)
    mixed = est.localize_batch(torch.stack([g, f]), num_samples=8, seed=[4, 5])
    np.testing.assert_allclose(mixed[1].samples, c.samples, atol=1e-5)
    with pytest.raises(ValueError, match="one int per tuple"):
        est.localize_batch(torch.stack([f, g]), seed=[1, 2, 3])
    with pytest.raises(ValueError, match=r"features must be \(B, 3, 16\)"):
        est.localize_batch(torch.zeros(1, 2, 16))
    with pytest.raises(ValueError, match="localize expects features"):
        est.localize(torch.zeros(1, 3, 16))


def test_in_bounds_uses_map_info(est):
    assert est.in_bounds(100.0, 50.0) and not est.in_bounds(0.0, 50.0) and not est.in_bounds(100.0, 90.0)
    e = est._estimate(np.tile([[10.0, 50.0, 0.0]], (4, 1)))
    assert e.in_bounds is False


def test_bfloat16_path_matches_float32_features(est):
    bf = Estimator(est.model, est.meta, precision="bfloat16")
    f32, f16 = est.encode_batch([scan(0)])[0], bf.encode(scan(0))
    assert f16.dtype == torch.float32
    assert torch.nn.functional.cosine_similarity(f32, f16, dim=0) > 0.99
    with pytest.raises(ValueError, match="precision"):
        Estimator(est.model, est.meta, precision="float16")


def test_missing_default_checkpoint_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(est_mod, "DEFAULT_CHECKPOINT", tmp_path / "absent.pt")
    with pytest.raises(CheckpointError, match="default checkpoint .*absent.pt is missing"):
        Estimator.from_checkpoint(None)


def test_package_import_is_light():
    code = "import sys, bevdiffloc_core; print('torch' in sys.modules, 'rclpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
    assert bevdiffloc_core.Estimator is Estimator and bevdiffloc_core.PoseEstimate is PoseEstimate


def test_inference_copy_computes_the_same_function():
    model = tiny_model()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
    img = torch.rand(2, 1, 32, 32, generator=torch.Generator().manual_seed(0))
    f = torch.randn(2, 3, 16, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        ref_feat = model.encode(img)
        ref_codes = model.sample(f, 4, 10, generator=torch.Generator().manual_seed(2))
        fast = model.inference_copy("float32")
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.mfa.modules())
        torch.testing.assert_close(fast.encode(img), ref_feat, atol=1e-5, rtol=0)
        codes = fast.sample(f, 4, 10, generator=torch.Generator().manual_seed(2))
        torch.testing.assert_close(codes, ref_codes, atol=1e-4, rtol=1e-4)
        bf = model.inference_copy("bfloat16")
        cos = torch.nn.functional.cosine_similarity(bf.encode(img), ref_feat, dim=1)
        assert cos.min() > 0.999
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())  # the original is untouched
    with pytest.raises(ValueError, match="precision"):
        model.inference_copy("int8")


def test_mean_pooling_model_is_the_pooled_cnn_and_survives_a_checkpoint(tmp_path):
    from bevdiffloc_core.checkpoint import load_checkpoint

    base = tiny_model().config
    cfg = base.replace(pooling="mean", cnn_widths=(4, 8, 12), cnn_blocks=(1, 1, 1))
    assert cfg.feature_dim == 12
    torch.manual_seed(0)
    model = BEVDiffLoc(cfg).eval()
    img = torch.rand(3, 1, 32, 32, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        f = model.encode(img)
        torch.testing.assert_close(f, model.mfa(img).mean((2, 3)))
        torch.testing.assert_close(model.inference_copy("float32").encode(img), f, atol=1e-5, rtol=0)
    path = save_checkpoint(tmp_path / "mean.pt", model, pose_stats=PoseCodec([0.0, 0.0], [1.0, 1.0]),
                           map_info={"frame_id": "map", "origin": [0, 0, 0], "bounds": [0, 0, 1, 1]})
    loaded, _ = load_checkpoint(path)
    assert loaded.config.pooling == "mean"
    with torch.inference_mode():
        torch.testing.assert_close(loaded.encode(img), f)
    # a config written before the field existed is the paper's ViT pooling
    d = base.to_dict()
    del d["pooling"]
    assert ModelConfig.from_dict(d).pooling == "vit"
    with pytest.raises(ValueError, match="pooling"):
        base.replace(pooling="max")


def test_thread_policy_auto_picks_one_thread_for_light_stages_and_all_for_heavy_ones():
    from bevdiffloc_core.model import get_preset

    def policy(preset: str, threads: int = 2, policy: str = "auto") -> Estimator:
        e = Estimator.__new__(Estimator)  # stage_threads only needs the stage MACs, the policy and the device
        e._config, e.threads, e.thread_policy = get_preset(preset), threads, policy
        e.device = torch.device("cpu")
        e._unit_macs = Estimator.stage_unit_macs(get_preset(preset))
        return e

    small, paper = policy("small"), policy("paper")
    # measured on 2 cores: one thread is faster for every small-preset stage and for the transformers
    # at batch 1; the paper CNN (8 rotations of 250 x 250) is faster on two
    assert [small.stage_threads(s, 1, 8) for s in ("cnn", "vit", "denoiser")] == [1, 1, 1]
    assert [paper.stage_threads(s, 1, 8) for s in ("cnn", "vit", "denoiser")] == [2, 1, 1]
    assert small.stage_threads("cnn", 16) == 2 and paper.stage_threads("vit", 16) == 2
    assert paper.stage_threads("denoiser", 32, 8) == 2
    assert policy("paper", 1).stage_threads("cnn", 1) == 1
    assert policy("paper", policy="fixed").stage_threads("cnn", 1) is None
    with pytest.raises(ValueError, match="unknown stage"):
        small.stage_threads("mfa", 1)
    # offline encoder batches: 16 small-preset scans, but paper-preset scans one at a time
    assert small.encode_batch_hint() == 16 and paper.encode_batch_hint() == 1


def test_thread_policies_give_the_same_poses_and_fixed_leaves_the_thread_count(tmp_path):
    path = save_checkpoint(tmp_path / "tiny.pt", tiny_model(), pose_stats=PoseCodec([0.0, 0.0], [10.0, 10.0]),
                           map_info={"frame_id": "map"})
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        fixed = Estimator.from_checkpoint(path, thread_policy="fixed")
        f_fixed = torch.stack([fixed.encode(scan(k)) for k in range(3)])
        p_fixed = fixed.localize(f_fixed, 4, 3, seed=1)
        assert torch.get_num_threads() == 2  # "fixed" with threads=None never touches the count
        auto = Estimator.from_checkpoint(path, threads=2)  # default policy "auto"
        assert auto.thread_policy == "auto" and auto.threads == 2
        f_auto = torch.stack([auto.encode(scan(k)) for k in range(3)])
        assert torch.get_num_threads() == 1  # tiny model: every stage is light -> one thread
        p_auto = auto.localize(f_auto, 4, 3, seed=1)
        torch.testing.assert_close(f_auto, f_fixed, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(p_auto.samples, p_fixed.samples, rtol=1e-4, atol=1e-4)
        with pytest.raises(ValueError, match="thread_policy"):
            Estimator.from_checkpoint(path, thread_policy="fast")
    finally:
        torch.set_num_threads(before)


def test_a_shared_estimator_gives_two_threads_the_results_of_one(est):
    """After ``share()`` the encoder in one thread and the sampler in another (the pipelined node)
    compute exactly what one thread computes, and nothing changes torch's thread count any more."""
    import threading

    clouds = [scan(40 + i) for i in range(6)]
    feats = [est.encode_batch([c])[0] for c in clouds]
    ref = [est.localize(torch.stack(feats[i:i + 3]), num_samples=4, steps=3, seed=0).pose for i in range(4)]
    est.share()
    assert torch.get_num_threads() == 1 and est.stage_threads("cnn", 64) is None
    got_feats, got_poses = [], []

    def encoder():
        got_feats.extend(est.encode_batch([c])[0] for c in clouds)

    def sampler():
        got_poses.extend(est.localize(torch.stack(feats[i:i + 3]), num_samples=4, steps=3, seed=0).pose
                         for i in range(4))

    threads = [threading.Thread(target=encoder), threading.Thread(target=sampler)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for a, b in zip(got_feats, feats, strict=True):
        torch.testing.assert_close(a, b)
    np.testing.assert_allclose(np.array(got_poses), np.array(ref), atol=1e-6)
    assert torch.get_num_threads() == 1


def test_covariance_model_scales_the_spread_and_adds_the_floor(tmp_path):
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, tiny_model(), pose_stats=PoseCodec([100.0, 50.0], [20.0, 10.0]), map_info={})
    e = Estimator.from_checkpoint(path, threads=1, cov_scale_xy=4.0, cov_scale_yaw=9.0, cov_floor_xy=0.5,
                                  cov_floor_yaw=0.1)
    rng = np.random.default_rng(3)
    samples = np.c_[rng.normal(100, 0.3, 8), rng.normal(50, 0.2, 8), rng.normal(0.5, 0.01, 8)]
    dev = samples - samples.mean(0)
    raw = dev.T @ dev / 8
    got = e._estimate(samples).covariance
    np.testing.assert_allclose(got[:2, :2], 4.0 * raw[:2, :2] + 0.25 * np.eye(2), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got[2, 2], 9.0 * raw[2, 2] + 0.01, rtol=1e-9)
    np.testing.assert_allclose(got[0, 2], 6.0 * raw[0, 2], rtol=1e-9, atol=1e-15)  # cross: sqrt(4 * 9)
    assert np.all(np.linalg.eigvalsh(got) > 0)
    e.set_covariance(1.0, 1.0, 0.05, 0.01)
    np.testing.assert_allclose(e._estimate(samples).covariance[0, 0], raw[0, 0] + 0.0025, rtol=1e-9)
    for bad in ((0.0, 1.0, 0.1, 0.1), (1.0, 1.0, float("nan"), 0.1), (1.0, -2.0, 0.1, 0.1)):
        with pytest.raises(ValueError, match="covariance scales and floors"):
            e.set_covariance(*bad)


def test_covariance_fit_recovers_a_known_model_and_covers_its_levels():
    from tools.model_alone import coverage, fit_covariance

    rng = np.random.default_rng(0)
    n = 4000
    a = rng.normal(size=(n, 3, 3)) * [0.05, 0.05, 0.002]
    spread = a @ a.transpose(0, 2, 1)  # random positive definite spreads, like 8 samples' covariance
    true = np.array([400.0, 100.0, 1.5, 0.01])
    root = np.sqrt([true[0], true[0], true[1]])
    cov = spread * np.outer(root, root) + np.diag([true[2] ** 2, true[2] ** 2, true[3] ** 2])
    err = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, 3)))
    fit = fit_covariance(spread, err)
    for level in (0.25, 0.5, 0.75, 0.95):
        xy, yaw = coverage(spread, err, fit, level)
        assert abs(xy - level) < 0.03 and abs(yaw - level) < 0.03
    assert fit[2] == pytest.approx(1.5, rel=0.3)  # here the yaw floor is hidden by the spread
    # the unfitted default (spread + a 5 cm floor) is far too confident for such errors
    assert coverage(spread, err, (1.0, 1.0, 0.05, 0.0087), 0.95)[0] < 0.2


def test_the_localizer_s_estimator_keeps_only_the_inference_copy_and_still_localizes():
    from bevdiffloc_core.localizer import load_estimator
    from bevdiffloc_core.params import LocalizerParams

    est = load_estimator(LocalizerParams(threads=1))
    assert est.model is None and est.net is not None  # the loaded model's weights are let go
    assert est.config.bev.size > 0
    rng = np.random.default_rng(0)
    code = est.code(rng.uniform(-30, 30, (5000, 3)).astype(np.float32))
    out = est.estimate([(code,) * est.tuple_size], 8, 2, 0, "denoiser")[0]
    assert np.all(np.isfinite(out.pose))
