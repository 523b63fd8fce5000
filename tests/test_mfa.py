"""MFA (Eq. 2) and ViT (Eq. 3): shapes, exact 90-degree equivariance, rotation grids, gated pooling."""

import math

import pytest
import torch
import torch.nn.functional as F

from bevdiffloc_core.bev import BEVConfig
from bevdiffloc_core.model import BEVDiffLoc, count_parameters, get_preset
from bevdiffloc_core.model.mfa import MFA, ResNetTrunk, rotation_grid, trunk_output_size
from bevdiffloc_core.model.vit import GatedPool, ViTEncoder

torch.set_num_threads(1)


def make_mfa(num_rotations: int, size: int = 48, seed: int = 0) -> MFA:
    torch.manual_seed(seed)
    trunk = ResNetTrunk(1, 8, (8, 16), (1, 1))
    mfa = MFA(trunk, num_rotations, size, trunk_output_size(size, 2))
    # random BN statistics so the test does not rely on identity normalisation
    for m in mfa.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    return mfa.eval()


def image(size: int = 48, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(2, 1, size, size, generator=g) > 0.8
    return mask.float() * torch.rand(2, 1, size, size, generator=g)


def test_trunk_output_sizes_match_reference_shapes():
    assert trunk_output_size(250, 2) == 32  # ResNet-34 stem + layer1 + layer2: [128, 32, 32]
    assert trunk_output_size(126, 2) == 16
    mfa = make_mfa(8, 48)
    out = mfa(image(48))
    assert out.shape == (2, 16, trunk_output_size(48, 2), trunk_output_size(48, 2))


def test_output_is_l2_normalised_over_channels():
    out = make_mfa(8)(image())
    norms = out.norm(dim=1)
    nonzero = norms > 1e-3
    assert nonzero.float().mean() > 0.5
    torch.testing.assert_close(norms[nonzero], torch.ones_like(norms[nonzero]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("num_rotations", [8, 4, 2])
def test_mfa_is_exactly_equivariant_to_90_degree_turns(num_rotations):
    mfa = make_mfa(num_rotations)
    img = image()
    with torch.no_grad():
        out = mfa(img)
        turns = (1, 2, 3) if num_rotations != 2 else (2,)
        for k in turns:
            out_rot = mfa(torch.rot90(img, k, dims=(-2, -1)))
            torch.testing.assert_close(out_rot, torch.rot90(out, k, dims=(-2, -1)), atol=1e-5, rtol=0)


def test_plain_cnn_is_not_equivariant():
    """The property above comes from MFA, not from the test input: a plain CNN breaks it."""
    mfa = make_mfa(1)
    img = image()
    with torch.no_grad():
        err = (mfa(torch.rot90(img, 1, dims=(-2, -1))) - torch.rot90(mfa(img), 1, dims=(-2, -1))).abs().max()
    assert err > 1e-2


def test_rotation_grid_turns_like_rot90():
    img = torch.rand(1, 3, 20, 20, generator=torch.Generator().manual_seed(0))
    for k in range(4):
        turned = F.grid_sample(img, rotation_grid(20, k * math.pi / 2), align_corners=False)
        torch.testing.assert_close(turned, torch.rot90(img, k, dims=(-2, -1)), atol=1e-5, rtol=0)
    # 45 + 45 degrees resamples twice, but on a smooth image it must be close to one 90-degree turn
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, 64), torch.linspace(-1, 1, 64), indexing="ij")
    smooth = torch.exp(-((xx - 0.3) ** 2 + (yy + 0.2) ** 2) * 8)[None, None]
    g45 = rotation_grid(64, math.pi / 4)
    twice = F.grid_sample(F.grid_sample(smooth, g45, align_corners=False), g45, align_corners=False)
    assert (twice - torch.rot90(smooth, 1, dims=(-2, -1))).abs().max() < 0.03
    assert (twice - torch.rot90(smooth, -1, dims=(-2, -1))).abs().max() > 0.3


def test_exact_path_matches_reference_style_resampling():
    """Building 135/225/315 from rot90 of the 45-degree image samples the same points as resampling
    every angle (the reference's way, written out here as Eq. 2), so both give the same features."""
    mfa = make_mfa(8)
    img = image()

    def turn(x, angle):
        grid = rotation_grid(x.shape[-1], angle).expand(x.shape[0], -1, -1, -1)
        return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)

    with torch.no_grad():
        exact = mfa(img)
        angles = [2 * math.pi * r / 8 for r in range(8)]
        back = [turn(mfa.trunk(turn(img, a)), -a) for a in angles]
        resampled = F.normalize(torch.stack(back).amax(0), p=2.0, dim=1, eps=1e-6)
    torch.testing.assert_close(exact, resampled, atol=1e-4, rtol=0)


def test_gated_pooling_is_eq3():
    torch.manual_seed(0)
    pool = GatedPool(6)
    tok = torch.randn(2, 5, 6)
    gate = torch.sigmoid(tok @ pool.fc.weight.T + pool.fc.bias)
    torch.testing.assert_close(pool(tok), (tok + gate * tok).mean(1))


def test_vit_shapes_and_token_grid():
    torch.manual_seed(0)
    vit = ViTEncoder(16, 32, dim=24, depth=1, heads=2).eval()
    assert vit.stem(torch.zeros(1, 16, 32, 32)).shape == (1, 24, 8, 8)
    assert vit(torch.randn(3, 16, 32, 32)).shape == (3, 24)
    odd = ViTEncoder(16, 13, dim=24, depth=1, heads=2).eval()
    assert odd.stem(torch.zeros(1, 16, 13, 13)).shape == (1, 24, 8, 8)


def test_small_preset_encode_shape_and_equivariant_features():
    cfg = get_preset("small")
    torch.manual_seed(0)
    model = BEVDiffLoc(cfg).eval()
    img = image(cfg.bev.size)
    with torch.no_grad():
        fmap = model.mfa(img)
        assert fmap.shape == (2, cfg.cnn_widths[-1], 16, 16)
        torch.testing.assert_close(model.mfa(torch.rot90(img, 1, dims=(-2, -1))),
                                   torch.rot90(fmap, 1, dims=(-2, -1)), atol=1e-5, rtol=0)
        assert model.encode(img).shape == (2, cfg.feature_dim)
    with pytest.raises(ValueError, match="BEV images"):
        model.encode(torch.zeros(1, 1, 50, 50))


def test_no_mfa_ablation_keeps_every_module():
    cfg = get_preset("small")
    full, plain = BEVDiffLoc(cfg), BEVDiffLoc(cfg.replace(num_rotations=1))
    assert count_parameters(full) == count_parameters(plain)
    assert [n for n, _ in full.named_modules()] == [n for n, _ in plain.named_modules()]


def test_bev_config_is_nested_for_both_presets():
    for name in ("paper", "small"):
        bev = get_preset(name).bev
        assert isinstance(bev, BEVConfig) and bev.nested and bev.size % 2 == 0
