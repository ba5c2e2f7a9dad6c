"""Scheduler maths against the check values of shared/docs/diffclone-model.md."""
import unittest

import numpy as np
import torch

from diffclone_ref import schedulers

DC = schedulers.DIFFCLONE_SCHEDULER


class BetaScheduleTest(unittest.TestCase):
    def test_squaredcos_check_values(self):
        betas = schedulers.betas_for(DC)
        abar = schedulers.alphas_cumprod_for(DC)
        self.assertEqual(betas.dtype, torch.float32)
        self.assertAlmostEqual(betas[0].item(), 6.3128e-4, delta=1e-8)
        self.assertAlmostEqual(betas[99].item(), 0.999, places=6)
        self.assertAlmostEqual(abar[49].item(), 0.49384, delta=1e-5)
        self.assertAlmostEqual(abar[98].item(), 2.4286e-4, delta=1e-8)

    def test_alphabar_is_float32_cumprod(self):
        abar = schedulers.alphas_cumprod_for(DC)
        alphas = (1.0 - schedulers.betas_for(DC)).numpy()
        want = np.cumprod(alphas, dtype=np.float32)  # sequential float32 products
        np.testing.assert_allclose(abar.numpy(), want, rtol=1e-6)

    def test_linear_and_scaled_linear_end_points(self):
        cfg = dict(DC, num_train_timesteps=1000, beta_schedule="linear")
        b = schedulers.betas_for(cfg)
        self.assertAlmostEqual(b[0].item(), 1e-4, places=9)
        self.assertAlmostEqual(b[-1].item(), 0.02, places=8)
        cfg = dict(cfg, beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012)
        b = schedulers.betas_for(cfg)
        self.assertAlmostEqual(b[0].item(), 0.00085, places=8)
        self.assertAlmostEqual(b[-1].item(), 0.012, places=8)
        self.assertAlmostEqual(b[500].item(), ((0.00085 ** .5 + 500 / 999 * (0.012 ** .5 - 0.00085 ** .5))) ** 2,
                               places=8)

    def test_unknown_schedule(self):
        with self.assertRaises(ValueError):
            schedulers.betas_for(dict(DC, beta_schedule="cosine"))


class TimestepsTest(unittest.TestCase):
    def ts(self, n, **kw):
        return schedulers.timesteps_for(dict(DC, **kw), n).tolist()

    def test_leading(self):
        self.assertEqual(self.ts(50), list(range(98, -1, -2)))
        self.assertEqual(self.ts(10), list(range(90, -1, -10)))
        self.assertEqual(self.ts(16), list(range(90, -1, -6)))
        self.assertEqual(self.ts(10, steps_offset=1), list(range(91, 0, -10)))

    def test_trailing(self):
        self.assertEqual(self.ts(10, timestep_spacing="trailing"), list(range(99, 0, -10)))
        # round(arange(100, 0, -100/3)) - 1: 100, 66.67, 33.33 -> 99, 66, 32
        self.assertEqual(self.ts(3, timestep_spacing="trailing"), [99, 66, 32])

    def test_linspace(self):
        # round(linspace(0, 99, 7)) with half to even: 16.5 -> 16, 49.5 -> 50, 82.5 -> 82
        self.assertEqual(self.ts(7, timestep_spacing="linspace"), [99, 82, 66, 50, 33, 16, 0])


class DDPMTest(unittest.TestCase):
    def setUp(self):
        self.s = schedulers.DDPMScheduler(DC)
        self.s.set_timesteps(50)

    def test_check_values(self):
        c_x0, c_xt, sigma = (v.item() for v in self.s.coefficients(98))
        self.assertAlmostEqual(c_x0, 0.041550271, delta=3e-8)
        self.assertAlmostEqual(c_xt, 0.332793781, delta=3e-8)
        self.assertAlmostEqual(sigma, 0.94185503, delta=3e-7)
        c_x0, c_xt, sigma = (v.item() for v in self.s.coefficients(2))
        self.assertAlmostEqual(c_x0, 0.81168, delta=1e-5)
        self.assertAlmostEqual(c_xt, 0.18832, delta=1e-5)
        self.assertAlmostEqual(sigma, 0.02264, delta=1e-5)

    def test_step_matches_formula(self):
        g = torch.Generator().manual_seed(0)
        x, eps, z = (torch.randn(16, 7, generator=g) for _ in range(3))
        abar = schedulers.alphas_cumprod_for(DC).double()
        for t in (98, 40, 0):
            ab_t = abar[t]
            ab_p = abar[t - 2] if t >= 2 else torch.tensor(1.0, dtype=torch.float64)
            a_t = ab_t / ab_p
            x0 = ((x.double() - (1 - ab_t).sqrt() * eps.double()) / ab_t.sqrt()).clamp(-1, 1)
            mu = (ab_p.sqrt() * (1 - a_t) / (1 - ab_t)) * x0 + (a_t.sqrt() * (1 - ab_p) / (1 - ab_t)) * x.double()
            if t > 0:
                mu = mu + ((1 - ab_p) / (1 - ab_t) * (1 - a_t)).clamp(min=1e-20).sqrt() * z.double()
            got = self.s.step(eps, t, x, noise=z)
            np.testing.assert_allclose(got.numpy(), mu.numpy(), atol=2e-5, err_msg=f"t={t}")

    def test_t0_needs_no_noise(self):
        x = torch.ones(4)
        self.s.step(torch.zeros(4), 0, x)  # no noise argument: fine at t = 0
        with self.assertRaises(ValueError):
            self.s.step(torch.zeros(4), 2, x)

    def test_sample_prediction_and_no_clip(self):
        s = schedulers.DDPMScheduler(dict(DC, prediction_type="sample", clip_sample=False))
        s.set_timesteps(50)
        x0 = torch.full((4,), 3.0)
        c_x0, c_xt, _ = s.coefficients(0)
        got = s.step(x0, 0, torch.zeros(4))
        np.testing.assert_allclose(got.numpy(), (c_x0 * 3.0).repeat(4).numpy(), rtol=1e-6)


class DDIMTest(unittest.TestCase):
    def test_eta0_matches_formula(self):
        s = schedulers.DDIMScheduler(DC)
        s.set_timesteps(10)
        abar = schedulers.alphas_cumprod_for(DC).double()
        g = torch.Generator().manual_seed(1)
        x, eps = torch.randn(112, generator=g), torch.randn(112, generator=g)
        for t in (90, 0):
            ab_t = abar[t]
            ab_p = abar[t - 10] if t >= 10 else torch.tensor(1.0, dtype=torch.float64)
            x0 = ((x.double() - (1 - ab_t).sqrt() * eps.double()) / ab_t.sqrt()).clamp(-1, 1)
            want = ab_p.sqrt() * x0 + (1 - ab_p).sqrt() * eps.double()
            np.testing.assert_allclose(s.step(eps, t, x).numpy(), want.numpy(), atol=2e-5)

    def test_eta_and_final_alpha(self):
        s = schedulers.DDIMScheduler(dict(DC, set_alpha_to_one=False))
        self.assertEqual(s.final_alpha_cumprod.item(), s.alphas_cumprod[0].item())
        s.set_timesteps(16)
        abar = s.alphas_cumprod.double()
        g = torch.Generator().manual_seed(2)
        x, eps, z = (torch.randn(112, generator=g) for _ in range(3))
        t, p = 48, 42
        ab_t, ab_p = abar[t], abar[p]
        x0 = ((x.double() - (1 - ab_t).sqrt() * eps.double()) / ab_t.sqrt()).clamp(-1, 1)
        sigma = 0.5 * ((1 - ab_p) / (1 - ab_t) * (1 - ab_t / ab_p)).sqrt()
        want = ab_p.sqrt() * x0 + (1 - ab_p - sigma ** 2).sqrt() * eps.double() + sigma * z.double()
        got = s.step(eps, t, x, eta=0.5, noise=z)
        np.testing.assert_allclose(got.numpy(), want.numpy(), atol=2e-5)


if __name__ == "__main__":
    unittest.main()
