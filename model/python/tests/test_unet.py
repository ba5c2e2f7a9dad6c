"""ConditionalUnet1D: state-dict names, sizes and the block maths of the spec."""
import math
import unittest

import torch
import torch.nn.functional as F

from diffclone_ref.unet import ConditionalResidualBlock1D, ConditionalUnet1D, SinusoidalPosEmb


class UnetShapeTest(unittest.TestCase):
    def test_default_config_size(self):
        sd = ConditionalUnet1D(device="meta").state_dict()
        self.assertEqual(len(sd), 148)
        self.assertEqual(sum(v.numel() for v in sd.values()), 94_679_303)

    def test_original_names_and_shapes(self):
        sd = {k: list(v.shape) for k, v in ConditionalUnet1D(device="meta").state_dict().items()}
        want = {
            "diffusion_step_encoder.1.weight": [1024, 256], "diffusion_step_encoder.3.weight": [256, 1024],
            "down_modules.0.0.blocks.0.block.0.weight": [256, 7, 5],
            "down_modules.0.0.blocks.0.block.1.weight": [256],
            "down_modules.0.0.residual_conv.weight": [256, 7, 1],
            "down_modules.1.2.conv.weight": [512, 512, 3],
            "mid_modules.0.cond_encoder.1.weight": [2048, 2311],
            "up_modules.0.0.blocks.0.block.0.weight": [512, 2048, 5],
            "up_modules.0.0.residual_conv.weight": [512, 2048, 1],
            "up_modules.1.2.conv.weight": [256, 256, 4],
            "final_conv.0.block.0.weight": [256, 256, 5], "final_conv.1.weight": [7, 256, 1],
        }
        for k, s in want.items():
            self.assertEqual(sd.get(k), s, k)
        self.assertNotIn("down_modules.2.2.conv.weight", sd)  # last level: no downsample
        self.assertNotIn("down_modules.0.1.residual_conv.weight", sd)  # cin == cout: identity

    def test_bias_only_film(self):
        sd = ConditionalUnet1D(cond_predict_scale=False, device="meta").state_dict()
        self.assertEqual(list(sd["mid_modules.0.cond_encoder.1.weight"].shape), [1024, 2311])

    def test_forward_shape(self):
        torch.manual_seed(0)
        m = ConditionalUnet1D(global_cond_dim=10, diffusion_step_embed_dim=16, down_dims=[16, 32, 64]).eval()
        with torch.no_grad():
            y = m(torch.randn(2, 16, 7), torch.tensor(3), torch.randn(2, 10))
            y2 = m(torch.randn(2, 16, 7), 3, torch.randn(2, 10))
        self.assertEqual(tuple(y.shape), (2, 16, 7))
        self.assertEqual(tuple(y2.shape), (2, 16, 7))


class BlockMathTest(unittest.TestCase):
    def test_sinusoidal(self):
        t = torch.tensor([0.0, 37.0])
        e = SinusoidalPosEmb(8)(t)
        f = [math.exp(-j * math.log(10000) / 3) for j in range(4)]
        want = [[math.sin(tt * fj) for fj in f] + [math.cos(tt * fj) for fj in f] for tt in (0.0, 37.0)]
        torch.testing.assert_close(e, torch.tensor(want), rtol=1e-5, atol=1e-6)

    def test_film_is_plain_scale(self):
        torch.manual_seed(0)
        rb = ConditionalResidualBlock1D(4, 8, cond_dim=5, kernel_size=3, n_groups=2).eval()
        x, c = torch.randn(2, 4, 6), torch.randn(2, 5)
        with torch.no_grad():
            h = rb.blocks[0](x)
            e = F.linear(F.mish(c), rb.cond_encoder[1].weight, rb.cond_encoder[1].bias)
            h = e[:, :8, None] * h + e[:, 8:, None]
            want = rb.blocks[1](h) + rb.residual_conv(x)
            torch.testing.assert_close(rb(x, c), want)


if __name__ == "__main__":
    unittest.main()
