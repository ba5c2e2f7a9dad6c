"""BatchNorm folding: the folded network computes what torchvision's eval-mode network does."""
import unittest

import numpy as np
import torch

from diffclone_ref import encoders
from tests import helpers


class FoldTest(unittest.TestCase):
    def check(self, arch, head, size):
        model, sd = helpers.make_encoder_state(arch, head, seed=3)
        model.eval()
        folded = encoders.fold_state_dict(sd)
        self.assertFalse([k for k in folded if ".bn" in k or k.startswith("bn")])
        self.assertFalse([k for k in folded if "downsample.0" in k or "downsample.1" in k])
        self.assertIn("layer2.0.downsample.weight", folded)
        x = torch.randn(2, 3, size, size, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            want = model(x)
            got = encoders.FoldedResNet(arch, head, folded).eval()(x)
            # float64: only the float32 rounding of the folded weights remains.
            got64 = encoders.FoldedResNet(arch, head, folded).double().eval()(x.double())
            want64 = model.double()(x.double())
        scale = want.abs().max().item()
        self.assertLess((got - want).abs().max().item(), 1e-4 * scale)
        self.assertLess((got64 - want64).abs().max().item(), 1e-5 * scale)

    def test_resnet18(self):
        self.check("resnet18", "none", 64)

    def test_resnet50(self):
        self.check("resnet50", "none", 64)

    def test_resnet34_deltas(self):
        self.check("resnet34", "deltas_mlp", 64)

    def test_fold_formula(self):
        rng = np.random.default_rng(0)
        w = rng.standard_normal((4, 3, 3, 3))
        g, b, m, v = rng.uniform(0.5, 1.5, 4), rng.standard_normal(4), rng.standard_normal(4), rng.uniform(0.5, 2, 4)
        conv = torch.nn.Conv2d(3, 4, 3, bias=False).double()
        bn = torch.nn.BatchNorm2d(4).double().eval()
        with torch.no_grad():
            conv.weight.copy_(torch.from_numpy(w))
            bn.weight.copy_(torch.from_numpy(g))
            bn.bias.copy_(torch.from_numpy(b))
            bn.running_mean.copy_(torch.from_numpy(m))
            bn.running_var.copy_(torch.from_numpy(v))
            x = torch.randn(1, 3, 8, 8, dtype=torch.float64)
            fw, fb = encoders.fold_bn(w, g, b, m, v)
            got = torch.nn.functional.conv2d(x, torch.from_numpy(fw), torch.from_numpy(fb))
            torch.testing.assert_close(got, bn(conv(x)), rtol=1e-12, atol=1e-12)


if __name__ == "__main__":
    unittest.main()
