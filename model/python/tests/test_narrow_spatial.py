"""Narrow ResNets and the spatial softmax head: the reference modules, width inference,
temperature folding, and export.py's errors on them."""
import os
import tempfile
import unittest

import numpy as np
import torch

import weights_format
from diffclone_ref import encoders, infer
from diffclone_ref.unet import ConditionalUnet1D, DiffusionAgentDecoder
from tests import helpers

K = 8  # keypoints
WIDTH = 16


def agent_for(emb_dim, seed=0):
    """A small decoder state for joints (7) + emb_dim features."""
    cfg = dict(helpers.UNET, global_cond_dim=7 + emb_dim)
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    obs, act = cfg["global_cond_dim"], helpers.HORIZON * cfg["input_dim"]
    stats = {"inp_mean": torch.randn(obs, generator=g),
             "inp_std": torch.rand(obs, generator=g) + 0.5,
             "out_mean": torch.randn(act, generator=g),
             "out_std": torch.rand(act, generator=g) + 0.5}
    return dict(DiffusionAgentDecoder(ConditionalUnet1D(**cfg), **stats).state_dict())


def randomize(model, temperature=None, seed=0):
    """BN statistics measured on a random batch (so activations stay well scaled), then
    perturbed with random affine (so folding shows); peaked keypoint maps, a non-1 temperature."""
    torch.manual_seed(seed)
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():
        for bn in bns:
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.normal_(0.0, 0.1)
            bn.momentum = None
            bn.reset_running_stats()
        model.train()
        model(torch.randn(4, 3, 96, 96))
        for bn in bns:
            bn.running_var.mul_(torch.empty_like(bn.running_var).uniform_(0.5, 2.0))
            bn.running_mean.add_(torch.randn_like(bn.running_mean) * 0.1 * bn.running_var.sqrt())
            bn.momentum = 0.1
        if temperature is not None:
            model.spatial_softmax.keypoints.weight.mul_(4.0)
            model.spatial_softmax.keypoints.bias.normal_(0.0, 0.5)
            model.spatial_softmax.temperature.fill_(temperature)
    return model.eval()


class ReferenceModuleTest(unittest.TestCase):
    def test_narrow_shapes_and_names(self):
        for arch, last, out_ch in (("resnet18", "layer4.1.conv2.weight", 8 * WIDTH),
                                   ("resnet34", "layer4.2.conv2.weight", 8 * WIDTH),
                                   ("resnet50", "layer4.2.conv3.weight", 32 * WIDTH)):
            sd = encoders.build_encoder(arch, "none", WIDTH).state_dict()
            ref = encoders.build_encoder(arch, "none").state_dict()
            self.assertEqual(sorted(sd), sorted(ref), arch)  # torchvision's names
            self.assertEqual(tuple(sd["conv1.weight"].shape), (WIDTH, 3, 7, 7))
            self.assertEqual(sd[last].shape[0], out_ch, arch)
            self.assertEqual(tuple(sd["layer2.0.downsample.0.weight"].shape)[:1],
                             (2 * WIDTH * (4 if arch == "resnet50" else 1),))
            self.assertEqual(encoders.output_dim(arch, WIDTH), out_ch)

    def test_width_64_is_torchvision(self):
        torch.manual_seed(0)
        a = encoders.NarrowResNet("resnet18", 64).state_dict()
        torch.manual_seed(0)
        b = encoders.build_encoder("resnet18").state_dict()
        self.assertEqual(list(a), list(b))
        for k in a:
            self.assertTrue(torch.equal(a[k], b[k]), k)

    def test_spatial_softmax_keys_and_output(self):
        model = encoders.ResNetSpatialSoftmax("resnet18", WIDTH, K)
        sd = model.state_dict()
        self.assertEqual(tuple(sd["spatial_softmax.keypoints.weight"].shape), (K, 8 * WIDTH, 1, 1))
        self.assertEqual(tuple(sd["spatial_softmax.keypoints.bias"].shape), (K,))
        self.assertEqual(tuple(sd["spatial_softmax.temperature"].shape), (1,))
        self.assertEqual(sd["spatial_softmax.temperature"].item(), 1.0)
        self.assertTrue(model.spatial_softmax.temperature.requires_grad)
        self.assertFalse([k for k in sd if k.startswith("fc.")])
        with torch.no_grad():
            y = model.eval()(torch.randn(2, 3, 64, 96))
        self.assertEqual(tuple(y.shape), (2, 2 * K))
        self.assertTrue(torch.all(y.abs() <= 1))
        alias = encoders.build_spatial_softmax_encoder("resnet18", WIDTH, K)
        self.assertIsInstance(alias, encoders.ResNetSpatialSoftmax)
        self.assertEqual({k: v.shape for k, v in alias.state_dict().items()},
                         {k: v.shape for k, v in sd.items()})

    def test_spatial_softmax_math(self):
        # One keypoint that is the single channel: all mass on the brightest position.
        ss = encoders.SpatialSoftmax(1, 1)
        with torch.no_grad():
            ss.keypoints.weight.fill_(1.0)
            ss.keypoints.bias.zero_()
            ss.temperature.fill_(0.01)
            fmap = torch.zeros(1, 1, 3, 5)
            fmap[0, 0, 2, 1] = 1.0  # row 2 of 3 (y = 1), column 1 of 5 (x = -0.5)
            torch.testing.assert_close(ss(fmap), torch.tensor([[-0.5, 1.0]]))
            # Uniform attention: the mean of the grid; a 1-wide map has x = -1 (linspace).
            torch.testing.assert_close(ss(torch.zeros(1, 1, 4, 1)), torch.tensor([[-1.0, 0.0]]))
            # Two keypoints: output is [x_0, y_0, x_1, y_1].
            ss2 = encoders.SpatialSoftmax(2, 2)
            ss2.keypoints.weight.copy_(torch.eye(2).view(2, 2, 1, 1))
            ss2.keypoints.bias.zero_()
            ss2.temperature.fill_(0.01)
            fmap = torch.zeros(1, 2, 3, 3)
            fmap[0, 0, 0, 2] = 1.0  # x = 1, y = -1
            fmap[0, 1, 1, 0] = 1.0  # x = -1, y = 0
            torch.testing.assert_close(ss2(fmap), torch.tensor([[1.0, -1.0, -1.0, 0.0]]))


class FoldingTest(unittest.TestCase):
    def test_temperature_fold_equals_unfolded_module(self):
        for arch, width in (("resnet18", WIDTH), ("resnet50", 8)):
            model = randomize(encoders.ResNetSpatialSoftmax(arch, width, K), temperature=0.37,
                              seed=1)
            folded = encoders.fold_state_dict(model.state_dict())
            self.assertNotIn("spatial_softmax.temperature", folded)
            sd = model.state_dict()
            np.testing.assert_allclose(folded["spatial_softmax.keypoints.weight"],
                                       sd["spatial_softmax.keypoints.weight"].numpy() / 0.37,
                                       rtol=1e-6)
            np.testing.assert_allclose(folded["spatial_softmax.keypoints.bias"],
                                       sd["spatial_softmax.keypoints.bias"].numpy() / 0.37,
                                       rtol=1e-6)
            x = torch.randn(2, 3, 96, 80, generator=torch.Generator().manual_seed(0))
            with torch.no_grad():
                want = model(x)
                net = encoders.FoldedResNet(arch, "spatial_softmax", folded, width).eval()
                got = net(x)
                # float64: only the float32 rounding of the folded weights remains.
                got64 = net.double()(x.double())
                want64 = model.double()(x.double())
                model.float()
            self.assertGreater(want.abs().max().item(), 0.1)  # not a flat attention
            self.assertLess((got - want).abs().max().item(), 1e-3, arch)
            self.assertLess((got64 - want64).abs().max().item(), 1e-4, arch)
            # Without the division the outputs would differ: the test can fail.
            unfolded = dict(folded)
            for key in ("spatial_softmax.keypoints.weight", "spatial_softmax.keypoints.bias"):
                unfolded[key] = sd[key].numpy()
            with torch.no_grad():
                wrong = encoders.FoldedResNet(arch, "spatial_softmax", unfolded, width).eval()(x)
            self.assertGreater((wrong - want).abs().max().item(), 1e-2)

    def test_zero_temperature_is_refused(self):
        model = encoders.ResNetSpatialSoftmax("resnet18", 8, 2)
        sd = dict(model.state_dict(), **{"spatial_softmax.temperature": torch.zeros(1)})
        with self.assertRaisesRegex(ValueError, "spatial_softmax.temperature"):
            encoders.fold_state_dict(sd)


class InferTest(unittest.TestCase):
    def test_infer_encoder(self):
        for arch in ("resnet18", "resnet34", "resnet50"):
            for head, k in (("none", None), ("deltas_mlp", None), ("spatial_softmax", 5)):
                shapes = infer.encoder_shapes(arch, head, 24, k)
                self.assertEqual(infer.infer_encoder(shapes),
                                 {"arch": arch, "head": head, "width": 24, "num_keypoints": k})
        self.assertEqual(infer.infer_encoder_arch(infer.encoder_shapes("resnet18", "none")),
                         ("resnet18", "none"))
        self.assertEqual(infer.infer_encoder(infer.encoder_shapes("resnet50", "none"))["width"], 64)


class ExportNarrowTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.dir = tempfile.TemporaryDirectory()
        cls.spatial_agent = cls.path("spatial_agent.pth")
        helpers.save_agent(cls.spatial_agent, agent_for(2 * K))
        cls.narrow_agent = cls.path("narrow_agent.pth")
        helpers.save_agent(cls.narrow_agent, agent_for(8 * WIDTH))
        cls.model = randomize(encoders.ResNetSpatialSoftmax("resnet18", WIDTH, K), 0.5, seed=2)
        cls.sd = dict(cls.model.state_dict())
        cls.spatial = cls.path("spatial.pth")
        torch.save(cls.sd, cls.spatial)

    @classmethod
    def tearDownClass(cls):
        cls.dir.cleanup()

    @classmethod
    def path(cls, name):
        return os.path.join(cls.dir.name, name)

    def export(self, agent, encoder, out, *extra):
        return helpers.run_export("--agent", agent, "--encoder", encoder, "--out", self.path(out),
                                  *extra)

    def test_spatial_export(self):
        rc, out = self.export(self.spatial_agent, self.spatial, "spatial.bin", "--dtype", "f16")
        self.assertEqual(rc, 0, out)
        meta, t = weights_format.read(self.path("spatial.bin"))
        enc = meta["encoder"]
        self.assertEqual((enc["arch"], enc["width"], enc["head"], enc["output_dim"]),
                         ("resnet18", WIDTH, "spatial_softmax", 2 * K))
        self.assertEqual(meta["layout"]["embedding_dim"], 2 * K)
        self.assertEqual(meta["layout"]["joint_dim"], 7)
        self.assertEqual(meta["unet"]["global_cond_dim"], 7 + 2 * K)
        self.assertEqual(list(t["encoder.conv1.weight"].shape), [WIDTH, 3, 7, 7])
        self.assertEqual(list(t["encoder.spatial_softmax.keypoints.weight"].shape),
                         [K, 8 * WIDTH, 1, 1])
        self.assertEqual(list(t["encoder.spatial_softmax.keypoints.bias"].shape), [K])
        self.assertFalse([k for k in t if "temperature" in k or "bn" in k])
        dtypes = {e["name"]: e["dtype"] for e in meta["tensors"]}
        self.assertEqual(dtypes["encoder.spatial_softmax.keypoints.weight"], "f16")
        self.assertEqual(dtypes["encoder.spatial_softmax.keypoints.bias"], "f32")
        # The bias carries the temperature (f32, exactly folded).
        np.testing.assert_allclose(t["encoder.spatial_softmax.keypoints.bias"],
                                   self.sd["spatial_softmax.keypoints.bias"].numpy() / 0.5,
                                   rtol=1e-6)

    def test_exported_file_computes_the_module(self):
        rc, out = self.export(self.spatial_agent, self.spatial, "spatial32.bin")
        self.assertEqual(rc, 0, out)
        _, t = weights_format.read(self.path("spatial32.bin"))
        folded = {k[len("encoder."):]: v for k, v in t.items() if k.startswith("encoder.")}
        x = torch.randn(2, 3, 128, 128, generator=torch.Generator().manual_seed(3))
        with torch.no_grad():
            want = self.model(x)
            got = encoders.FoldedResNet("resnet18", "spatial_softmax", folded, WIDTH).eval()(x)
        self.assertLess((got - want).abs().max().item(), 1e-4)

    def test_narrow_without_head_and_crop_options(self):
        narrow = randomize(encoders.build_encoder("resnet18", "none", WIDTH))
        path = self.path("narrow.pth")
        torch.save(dict(narrow.state_dict(), **{"fc.weight": torch.zeros(1000, 8 * WIDTH),
                                                "fc.bias": torch.zeros(1000)}), path)
        rc, out = self.export(self.narrow_agent, path, "narrow.bin", "--resize", "144",
                              "--crop", "128")
        self.assertEqual(rc, 0, out)
        meta, t = weights_format.read(self.path("narrow.bin"))
        self.assertEqual((meta["encoder"]["width"], meta["encoder"]["output_dim"]),
                         (WIDTH, 8 * WIDTH))
        self.assertEqual((meta["encoder"]["resize"], meta["encoder"]["crop"],
                          meta["layout"]["image_size"]), (144, 128, 128))
        self.assertEqual(list(t["encoder.layer4.0.downsample.weight"].shape),
                         [8 * WIDTH, 4 * WIDTH, 1, 1])
        rc, out = self.export(self.narrow_agent, path, "narrow_bad.bin", "--crop", "300")
        self.assertEqual(rc, 1, out)
        self.assertIn("--crop 300 must be in [1, --resize 256]", out)

    def test_wide_encoder_on_a_narrow_agent_is_refused(self):
        # The agent was trained on 7 + 2K = 23 inputs; a 512-d encoder leaves no room.
        moco = self.path("plain64.pth")
        torch.save(helpers.make_encoder_state("resnet18")[1], moco)
        rc, out = self.export(self.spatial_agent, moco, "x.bin")
        self.assertEqual(rc, 1, out)
        self.assertIn("no room for joints", out)

    def test_shape_errors_name_the_tensor(self):
        cases = [
            ("layer2.0.conv1.weight", torch.zeros(2 * WIDTH, WIDTH + 1, 3, 3),
             f"layer2.0.conv1.weight  expected [{2 * WIDTH}, {WIDTH}, 3, 3], "
             f"got [{2 * WIDTH}, {WIDTH + 1}, 3, 3]"),
            ("spatial_softmax.keypoints.weight", torch.zeros(K, 8 * WIDTH + 2, 1, 1),
             f"spatial_softmax.keypoints.weight  expected [{K}, {8 * WIDTH}, 1, 1], "
             f"got [{K}, {8 * WIDTH + 2}, 1, 1]"),
            ("spatial_softmax.keypoints.bias", torch.zeros(K + 1),
             f"spatial_softmax.keypoints.bias  expected [{K}], got [{K + 1}]"),
            ("spatial_softmax.temperature", torch.ones(2),
             "spatial_softmax.temperature  expected [1], got [2]"),
            ("layer4.1.bn2.running_var", None,
             f"layer4.1.bn2.running_var  expected shape [{8 * WIDTH}]"),
        ]
        for key, value, message in cases:
            sd = dict(self.sd)
            if value is None:
                del sd[key]
            else:
                sd[key] = value
            path = self.path("bad.pth")
            torch.save(sd, path)
            rc, out = self.export(self.spatial_agent, path, "bad.bin")
            self.assertEqual(rc, 1, out)
            self.assertIn("width 16 (head spatial_softmax, 8 keypoints)", out)
            self.assertIn(message, out)
            self.assertFalse(os.path.exists(self.path("bad.bin")))

    def test_bad_width_and_temperature(self):
        sd = dict(self.sd, **{"spatial_softmax.temperature": torch.zeros(1)})
        torch.save(sd, self.path("t0.pth"))
        rc, out = self.export(self.spatial_agent, self.path("t0.pth"), "t0.bin")
        self.assertEqual(rc, 1, out)
        self.assertIn("spatial_softmax.temperature is 0.0: it must be finite and non-zero", out)
        sd = dict(self.sd, **{"conv1.weight": torch.zeros(2000, 3, 7, 7)})
        torch.save(sd, self.path("w.pth"))
        rc, out = self.export(self.spatial_agent, self.path("w.pth"), "w.bin")
        self.assertEqual(rc, 1, out)
        self.assertIn("conv1.weight has shape [2000, 3, 7, 7]: the encoder width", out)


if __name__ == "__main__":
    unittest.main()
