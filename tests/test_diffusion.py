"""DDIM schedule and sampler (Eq. 4, Eq. 6): trailing steps, direct transcription, exact oracle."""

import numpy as np
import pytest
import torch

from bevdiffloc_core.model import DDIMScheduler

torch.set_num_threads(1)


def abar_numpy(k_total=100, b0=1e-4, b1=0.1):
    return np.cumprod(1.0 - np.linspace(b0, b1, k_total))


def test_schedule_matches_linear_betas():
    s = DDIMScheduler()
    np.testing.assert_allclose(s.alphas_cumprod.numpy(), abar_numpy(), rtol=1e-12)
    assert s.betas[0].item() == pytest.approx(1e-4) and s.betas[-1].item() == pytest.approx(0.1)
    assert s.alpha_bar(99) == pytest.approx(0.0056, abs=5e-4)
    assert s.alpha_bar(-1) == 1.0


def test_trailing_timesteps():
    s = DDIMScheduler()
    assert s.set_timesteps(10).tolist() == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    assert s.prev_timestep(99) == 89 and s.prev_timestep(9) == -1
    assert s.set_timesteps(15).tolist()[0] == 99 and s.set_timesteps(15).tolist()[-1] == 6
    assert s.set_timesteps(1).tolist() == [99]
    with pytest.raises(ValueError, match="num_inference_steps"):
        s.set_timesteps(0)
    s.set_timesteps(10)
    with pytest.raises(ValueError, match="not in the inference schedule"):
        s.step(torch.zeros(2), 50, torch.zeros(2))


def test_step_equals_direct_transcription_of_eq6():
    s = DDIMScheduler()
    s.set_timesteps(10)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5, 3, 4, generator=g, dtype=torch.float64)
    eps = torch.randn(5, 3, 4, generator=g, dtype=torch.float64)
    ab = abar_numpy()
    for k, k_prev in [(99, 89), (49, 39), (9, None)]:
        a_k, a_p = ab[k], (1.0 if k_prev is None else ab[k_prev])
        expected = np.sqrt(a_p) * (x.numpy() - np.sqrt(1 - a_k) * eps.numpy()) / np.sqrt(a_k) \
            + np.sqrt(1 - a_p) * eps.numpy()
        np.testing.assert_allclose(s.step(eps, k, x).prev_sample.numpy(), expected, rtol=1e-12, atol=1e-12)


def test_add_noise_is_eq4_and_oracle_step_inverts_it():
    s = DDIMScheduler()
    s.set_timesteps(10)
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(6, 3, 4, generator=g)
    noise = torch.randn(6, 3, 4, generator=g)
    k = torch.full((6,), 59)
    xk = s.add_noise(x0, noise, k)
    ab = abar_numpy()[59]
    torch.testing.assert_close(xk, (np.sqrt(ab) * x0 + np.sqrt(1 - ab) * noise).float())
    out = s.step(noise, 59, xk)
    torch.testing.assert_close(out.pred_original_sample, x0, atol=1e-5, rtol=0)
    # deterministic DDIM with the true noise lands exactly on the forward marginal of the next step
    nxt = s.add_noise(x0, noise, torch.full((6,), 49))
    torch.testing.assert_close(out.prev_sample, nxt, atol=1e-5, rtol=0)


def test_full_chain_with_exact_noise_oracle_returns_clean_pose():
    """From pure noise, an oracle that knows x0 gives x0 after the last (trailing) step, abar = 1."""
    s = DDIMScheduler()
    s.set_timesteps(10)
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(4, 3, 4, generator=g, dtype=torch.float64)
    x = torch.randn(4, 3, 4, generator=g, dtype=torch.float64)
    for k in s.timesteps.tolist():
        a = s.alpha_bar(k)
        eps = (x - np.sqrt(a) * x0) / np.sqrt(1 - a)
        out = s.step(eps, k, x)
        x = out.prev_sample
    torch.testing.assert_close(x, x0, atol=1e-9, rtol=0)
    torch.testing.assert_close(out.pred_original_sample, x0, atol=1e-9, rtol=0)


def test_eta_noise_is_seeded_and_zero_eta_is_deterministic():
    s = DDIMScheduler()
    s.set_timesteps(10)
    x, eps = torch.ones(3, 4), torch.zeros(3, 4)
    a = s.step(eps, 49, x, eta=1.0, generator=torch.Generator().manual_seed(5)).prev_sample
    b = s.step(eps, 49, x, eta=1.0, generator=torch.Generator().manual_seed(5)).prev_sample
    c = s.step(eps, 49, x, eta=0.0).prev_sample
    torch.testing.assert_close(a, b)
    assert (a - c).abs().max() > 1e-3


def test_invalid_schedule_is_rejected():
    with pytest.raises(ValueError, match="beta"):
        DDIMScheduler(100, 0.2, 0.1)
    with pytest.raises(ValueError, match="num_train_timesteps"):
        DDIMScheduler(0)


def test_clip_range_clamps_x0_and_keeps_the_update_consistent():
    sched = DDIMScheduler()
    sched.set_timesteps(10)
    g = torch.Generator().manual_seed(3)
    x0 = torch.tensor([[0.3, -0.2, 0.6, 0.8]])
    eps = torch.randn((1, 4), generator=g, dtype=torch.float64).float()
    k = 99
    x_k = sched.add_noise(x0, eps, torch.tensor([k]))
    lo, hi = torch.tensor([-1.0, -1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0, 1.0])
    # an exact noise oracle inside the range: clipping changes nothing
    plain = sched.step(eps, k, x_k)
    clipped = sched.step(eps, k, x_k, clip_range=(lo, hi))
    torch.testing.assert_close(clipped.prev_sample, plain.prev_sample, atol=1e-5, rtol=0)
    # a wrong noise estimate throws x0_hat far outside: it is clamped, and the next sample is the
    # DDIM update of the clamped x0 with the noise that explains x_k from it
    bad = eps + 0.8
    out = sched.step(bad, k, x_k, clip_range=(lo, hi))
    x0_raw = sched.step(bad, k, x_k).pred_original_sample
    assert (x0_raw.abs() > 1.0).any()
    assert bool(((out.pred_original_sample >= lo) & (out.pred_original_sample <= hi)).all())
    ab_t, ab_p = sched.alpha_bar(k), sched.alpha_bar(sched.prev_timestep(k))
    eps_c = (x_k - ab_t ** 0.5 * out.pred_original_sample) / (1 - ab_t) ** 0.5
    torch.testing.assert_close(out.prev_sample, ab_p ** 0.5 * out.pred_original_sample
                               + (1 - ab_p) ** 0.5 * eps_c, atol=1e-5, rtol=0)
