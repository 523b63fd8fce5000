"""A tiny denoiser trained on a two-mode pose distribution: DDIM samples both modes, the Estimator's
densest-cluster pose picks one of them (not the midpoint), and sampling is seeded."""

import numpy as np
import pytest
import torch

from bevdiffloc_core.bev import BEVConfig
from bevdiffloc_core.estimator import Estimator
from bevdiffloc_core.model import BEVDiffLoc, ModelConfig, PoseCodec

torch.set_num_threads(1)

# Two modes of the newest frame's pose (x, y, yaw) with the same features ("two similar streets").
MODE_A = np.array([1.0, 1.0, 0.0])
MODE_B = np.array([-1.0, -1.0, np.pi / 2])


def tiny_config() -> ModelConfig:
    return ModelConfig(bev=BEVConfig(half_size=8.0, resolution=0.5, leaf=0.5, saturation=5), cnn_stem=4,
                       cnn_widths=(4, 4), cnn_blocks=(1, 1), vit_dim=8, vit_depth=1, vit_heads=2,
                       den_dim=64, den_layers=2, den_heads=4, den_ff=128, den_harmonics=2, den_time_dim=32,
                       name="toy")


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    model = BEVDiffLoc(tiny_config())
    codec = PoseCodec([0.0, 0.0], [1.0, 1.0])
    opt = torch.optim.Adam(model.denoiser.parameters(), lr=5e-3)
    steps = 300
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(0)
    feats = torch.zeros(128, 3, model.config.feature_dim)
    modes = torch.as_tensor(codec.encode(np.stack([MODE_A, MODE_B])), dtype=torch.float32)  # (2, 4)
    model.train()
    for _ in range(steps):
        pick = torch.randint(0, 2, (128,), generator=gen)
        x0 = modes[pick].unsqueeze(1).expand(-1, 3, -1)  # all three frames in the same mode
        loss = model.loss(feats, x0, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    return model, codec, float(loss.detach())


def test_samples_cover_both_modes(trained):
    model, codec, loss = trained
    assert loss < 0.25
    codes = model.sample(torch.zeros(1, 3, model.config.feature_dim), num_samples=400, steps=10,
                         generator=torch.Generator().manual_seed(3))
    poses = codec.decode(codes[0, :, -1].double().numpy())
    in_a = np.linalg.norm(poses[:, :2] - MODE_A[:2], axis=1) < 0.5
    in_b = np.linalg.norm(poses[:, :2] - MODE_B[:2], axis=1) < 0.5
    assert in_a.mean() > 0.25 and in_b.mean() > 0.25 and (in_a | in_b).mean() > 0.9
    np.testing.assert_allclose(poses[in_a, :2].mean(0), MODE_A[:2], atol=0.05)
    np.testing.assert_allclose(poses[in_b, :2].mean(0), MODE_B[:2], atol=0.05)
    yaw_a = np.arctan2(np.sin(poses[in_a, 2]).mean(), np.cos(poses[in_a, 2]).mean())
    yaw_b = np.arctan2(np.sin(poses[in_b, 2]).mean(), np.cos(poses[in_b, 2]).mean())
    assert abs(yaw_a - MODE_A[2]) < 0.05 and abs(yaw_b - MODE_B[2]) < 0.05


def test_estimator_pose_is_one_mode_not_the_midpoint(trained):
    model, codec, _ = trained
    est = Estimator(model, {"codec": codec, "map_info": {}}, r_xy=0.5)
    feats = torch.zeros(3, model.config.feature_dim)
    for seed in range(3):
        e = est.localize(feats, num_samples=32, seed=seed)
        d = min(np.linalg.norm(e.pose[:2] - MODE_A[:2]), np.linalg.norm(e.pose[:2] - MODE_B[:2]))
        assert d < 0.1
        assert np.linalg.norm(e.pose[:2]) > 1.0  # the midpoint (0, 0) is far from both modes
        dyaw = np.abs(np.angle(np.exp(1j * (e.samples[:, 2] - e.yaw))))
        members = (np.linalg.norm(e.samples[:, :2] - e.pose[:2], axis=1) <= 0.5) & (dyaw <= np.deg2rad(10))
        assert e.confidence == pytest.approx(members.mean())
        assert 0.2 < e.confidence < 0.8  # both modes are sampled, so neither has all samples
        assert np.all(np.linalg.eigvalsh(e.covariance) > 0)


def test_sampling_is_deterministic_with_a_seed(trained):
    model, _, _ = trained
    f = torch.zeros(2, 3, model.config.feature_dim)
    a = model.sample(f, 8, 10, generator=torch.Generator().manual_seed(7))
    b = model.sample(f, 8, 10, generator=torch.Generator().manual_seed(7))
    c = model.sample(f, 8, 10, generator=torch.Generator().manual_seed(8))
    assert a.shape == (2, 8, 3, 4)
    assert torch.equal(a, b) and not torch.equal(a, c)
