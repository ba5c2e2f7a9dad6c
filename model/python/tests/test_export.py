"""export.py run as a user would: a good export, and the failures it must report."""
import os
import subprocess
import sys
import tempfile
import unittest

import numpy as np
import torch
from PIL import Image
from torchvision import transforms

import weights_format
from diffclone_ref import encoders
from tests import helpers


class ExportTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.dir = tempfile.TemporaryDirectory()
        d = cls.dir.name
        cls.decoder = helpers.make_decoder_state()
        cls.agent = os.path.join(d, "Agent.pth")
        helpers.save_agent(cls.agent, cls.decoder)
        cls.stats = os.path.join(d, "policy_stats.pkl")
        helpers.save_stats(cls.stats, helpers.make_stats())
        cls.config = os.path.join(d, "hydra.yaml")
        helpers.write_config(cls.config)
        cls.enc_model, enc_sd = helpers.make_encoder_state("resnet18")
        cls.enc_sd = enc_sd
        cls.moco = os.path.join(d, "moco.pth.tar")
        sd = {"module.encoder_q." + k: v for k, v in enc_sd.items()}
        sd["module.encoder_q.fc.0.weight"] = torch.zeros(512, 512)
        sd["module.encoder_k.conv1.weight"] = torch.zeros(64, 3, 7, 7)
        torch.save({"epoch": 1, "state_dict": sd}, cls.moco)

    @classmethod
    def tearDownClass(cls):
        cls.dir.cleanup()

    def path(self, name):
        return os.path.join(self.dir.name, name)

    def export(self, *extra, agent=None, encoder=None, out="m.bin"):
        return helpers.run_export("--agent", agent or self.agent, "--stats", self.stats,
                                  "--config", self.config, "--encoder", encoder or self.moco,
                                  "--out", self.path(out), *extra)

    def test_good_export(self):
        rc, out = self.export("--dtype", "bf16", "--execute_steps", "4", out="good.bin")
        self.assertEqual(rc, 0, out)
        meta, t = weights_format.read(self.path("good.bin"))
        self.assertEqual(meta["unet"], helpers.UNET)
        self.assertEqual(meta["layout"], {"joint_dim": 7, "embedding_dim": 512, "horizon": 8,
                                          "action_dim": 7, "execute_steps": 4, "image_size": 224,
                                          "n_obs_steps": 1})
        self.assertEqual(meta["encoder"]["arch"], "resnet18")
        self.assertEqual(meta["encoder"]["head"], "none")
        self.assertEqual(meta["scheduler"]["beta_schedule"], "squaredcos_cap_v2")
        self.assertEqual(meta["scheduler"]["num_inference_steps"], 50)
        self.assertEqual({s["role"] for s in meta["provenance"]["sources"]},
                         {"agent", "stats", "config", "encoder"})
        self.assertFalse([k for k in t if "bn" in k or "encoder.fc" in k])
        dtypes = {e["name"]: e["dtype"] for e in meta["tensors"]}
        self.assertEqual(dtypes["encoder.conv1.weight"], "bf16")
        self.assertEqual(dtypes["encoder.conv1.bias"], "f32")
        self.assertEqual(dtypes["unet.down_modules.0.0.blocks.0.block.1.weight"], "f32")
        self.assertEqual(dtypes["normalizer.inp_std"], "f32")
        n_unet = len([k for k in t if k.startswith("unet.")])
        self.assertEqual(n_unet, len([k for k in self.decoder if k.startswith("model.")]))
        np.testing.assert_array_equal(t["normalizer.out_mean"], self.decoder["out_mean"].numpy())
        np.testing.assert_array_equal(t["unet.final_conv.1.bias"], self.decoder["model.final_conv.1.bias"].numpy())
        folded = encoders.fold_state_dict(self.enc_sd)
        np.testing.assert_array_equal(t["encoder.layer3.0.downsample.bias"], folded["layer3.0.downsample.bias"])

    def test_int8_export(self):
        rc, out = self.export("--dtype", "int8", "--int8-keep", "none", out="int8.bin")
        self.assertEqual(rc, 0, out)
        meta, t = weights_format.read(self.path("int8.bin"))
        entries = {e["name"]: e for e in meta["tensors"]}
        self.assertEqual(entries["encoder.conv1.weight"]["dtype"], "bf16")
        self.assertEqual(entries["unet.final_conv.1.bias"]["dtype"], "f32")
        quantized = [n for n, e in entries.items() if e["dtype"] == "i8"]
        self.assertTrue(quantized)
        for key, value in self.decoder.items():
            if not key.startswith("model.") or value.dim() < 2:
                continue
            name = "unet." + key[len("model."):]
            e = entries[name]
            self.assertEqual(e["dtype"], "i8", name)
            # The output channels: axis 1 of a transposed convolution's [in, out, k].
            axis = 1 if ".2.conv." in name and name.startswith("unet.up_modules") else 0
            self.assertEqual(e["scale_axis"], axis, name)
            w = value.float().numpy()
            others = tuple(d for d in range(w.ndim) if d != axis)
            step = (np.abs(w).max(axis=others) / 127).reshape([-1 if d == axis else 1
                                                                for d in range(w.ndim)])
            self.assertTrue(np.all(np.abs(t[name] - w) <= 0.5001 * step + 1e-12), name)
        # --int8-keep: the named parts stay f16.
        rc, out = self.export("--dtype", "int8", "--int8-keep", "final_conv", out="keep.bin")
        self.assertEqual(rc, 0, out)
        meta, _ = weights_format.read(self.path("keep.bin"))
        kept = {e["name"]: e["dtype"] for e in meta["tensors"] if e["name"].startswith("unet.final_conv")
                and e["name"].endswith("weight") and len(e["shape"]) >= 2}
        self.assertTrue(kept)
        self.assertEqual(set(kept.values()), {"f16"})
        # The default, auto: the outermost level (the helpers' U-Net has two: the first down
        # module, up_modules.0 and final_conv) in f16, the rest int8.
        rc, out = self.export("--dtype", "int8", out="auto.bin")
        self.assertEqual(rc, 0, out)
        meta, _ = weights_format.read(self.path("auto.bin"))
        weights = {e["name"][len("unet."):]: e["dtype"] for e in meta["tensors"]
                   if e["name"].startswith("unet.") and len(e["shape"]) >= 2}
        outer = ("down_modules.0.", "up_modules.0.", "final_conv.")
        self.assertEqual({d for n, d in weights.items() if n.startswith(outer)}, {"f16"})
        self.assertEqual({d for n, d in weights.items() if not n.startswith(outer)}, {"i8"})
        rc, out = helpers.run_export("--bc", self.agent, "--encoder", "none", "--dtype", "int8",
                                     "--out", self.path("bc_int8.bin"))
        self.assertEqual(rc, 2)
        self.assertIn("--dtype int8", out)

    def calibration_dir(self):
        """Four small frames (JPEG and PNG) and a file that is not an image, in their own dir."""
        d = self.path("calib")
        if not os.path.isdir(d):
            os.makedirs(os.path.join(d, "sub"))
            rng = np.random.default_rng(3)
            for i, name in enumerate(("a.jpg", "b.png", "sub/c.jpg", "sub/d.png")):
                y, x = np.mgrid[0:96, 0:128]
                img = np.stack([x * 2, y * 2, (x + y + 40 * i) % 256], -1) + rng.normal(0, 20, (96, 128, 3))
                Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(os.path.join(d, name))
            with open(os.path.join(d, "notes.txt"), "w") as f:
                f.write("not an image")
        return d

    def test_int8_encoder_calibration(self):
        calib = self.calibration_dir()
        rc, out = self.export("--dtype", "int8", "--calibration", calib, out="int8_enc.bin")
        self.assertEqual(rc, 0, out)
        meta, t = weights_format.read(self.path("int8_enc.bin"))
        self.assertEqual(meta["provenance"]["calibration"], {"images": 4, "sources": [calib]})
        entries = {e["name"]: e for e in meta["tensors"]}
        self.assertEqual(entries["encoder.conv1.weight"]["dtype"], "bf16")  # The stem.
        convs = [n[: -len(".weight")] for n, e in entries.items() if n.startswith("encoder.")
                 and n.endswith(".weight") and len(e["shape"]) == 4]
        self.assertEqual(len(convs), 20)  # ResNet-18: the stem, 16 block convs, 3 downsamples.
        for conv in convs:
            if conv != "encoder.conv1":
                self.assertEqual(entries[conv + ".weight"]["dtype"], "i8", conv)
                self.assertEqual(entries[conv + ".weight"]["scale_axis"], 0, conv)
            self.assertEqual(entries[conv + ".output_max"]["shape"], [1], conv)
            self.assertGreater(float(t[conv + ".output_max"][0]), 0, conv)
        # The last block's range is the largest value of layer4's output, computed here with the
        # unfolded torchvision model on the same preprocessing.
        paths = sorted(os.path.join(r, f) for r, _, fs in os.walk(calib) for f in fs
                       if not f.endswith(".txt"))
        tf = transforms.Compose([transforms.Resize(encoders.RESIZE), transforms.CenterCrop(encoders.CROP),
                                 transforms.ToTensor(),
                                 transforms.Normalize(encoders.IMAGENET_MEAN, encoders.IMAGENET_STD)])
        x = torch.stack([tf(Image.open(p).convert("RGB")) for p in paths])
        m = self.enc_model.eval()
        with torch.no_grad():
            f = m.layer4(m.layer3(m.layer2(m.layer1(m.maxpool(m.relu(m.bn1(m.conv1(x))))))))
        self.assertAlmostEqual(float(t["encoder.layer4.1.conv2.output_max"][0]), f.max().item(),
                               delta=1e-4 * f.max().item())
        # At most N images, and what is refused.
        rc, out = self.export("--dtype", "int8", "--calibration", calib, "--calibration-count", "2",
                              out="int8_two.bin")
        self.assertEqual(rc, 0, out)
        self.assertEqual(weights_format.read(self.path("int8_two.bin"))[0]["provenance"]["calibration"]["images"], 2)
        rc, out = self.export("--dtype", "bf16", "--calibration", calib, out="no.bin")
        self.assertEqual(rc, 2)
        self.assertIn("only with --dtype int8", out)
        missing = self.path("no_such_dir")
        rc, out = self.export("--dtype", "int8", "--calibration", missing, out="no.bin")
        self.assertEqual(rc, 1)
        self.assertIn(missing, out)
        empty = self.path("empty_calib")
        os.makedirs(empty, exist_ok=True)
        rc, out = self.export("--dtype", "int8", "--calibration", empty, out="no.bin")
        self.assertEqual(rc, 1)
        self.assertIn("no .jpg/.jpeg/.png calibration images", out)
        not_image = os.path.join(calib, "notes.txt")
        rc, out = self.export("--dtype", "int8", "--calibration", not_image, out="no.bin")
        self.assertEqual(rc, 1)
        self.assertIn("cannot read it as an image", out)
        self.assertFalse(os.path.exists(self.path("no.bin")))

    def test_int8_from_an_existing_file(self):
        """tools/int8_from_weights.py on an f32 export writes what export.py --dtype int8 would."""
        calib = self.calibration_dir()
        rc, out = self.export(out="f32.bin")
        self.assertEqual(rc, 0, out)
        rc, out = self.export("--dtype", "int8", "--calibration", calib, out="direct.bin")
        self.assertEqual(rc, 0, out)
        p = subprocess.run([sys.executable, os.path.join(helpers.PYTHON_DIR, "tools", "int8_from_weights.py"),
                            self.path("f32.bin"), "--out", self.path("converted.bin"),
                            "--calibration", calib], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                           text=True)
        self.assertEqual(p.returncode, 0, p.stdout)
        m1, direct = weights_format.read(self.path("direct.bin"), widen=False)
        m2, converted = weights_format.read(self.path("converted.bin"), widen=False)
        self.assertEqual(m2["provenance"]["converted_from"]["path"], self.path("f32.bin"))
        self.assertEqual(m1["layout"], m2["layout"])
        self.assertEqual(set(direct), set(converted))
        d1 = {e["name"]: e["dtype"] for e in m1["tensors"]}
        d2 = {e["name"]: e["dtype"] for e in m2["tensors"]}
        for name, a in direct.items():
            if d1[name] == "i8":
                self.assertEqual(d2[name], "i8", name)
                np.testing.assert_array_equal(a.q, converted[name].q, err_msg=name)
            elif name.endswith(".output_max"):
                np.testing.assert_allclose(a, converted[name], rtol=1e-5, err_msg=name)
        # The U-Net's types agree (the kept level f16); the stem keeps the source's type (f32
        # here) where export.py writes bf16.
        self.assertEqual({n: d for n, d in d1.items() if n.startswith("unet.")},
                         {n: d for n, d in d2.items() if n.startswith("unet.")})
        self.assertEqual((d1["encoder.conv1.weight"], d2["encoder.conv1.weight"]), ("bf16", "f32"))
        # Without --calibration an int8 encoder stays as it is: converting the converted file
        # again changes no tensor.
        p = subprocess.run([sys.executable, os.path.join(helpers.PYTHON_DIR, "tools", "int8_from_weights.py"),
                            self.path("converted.bin"), "--out", self.path("again.bin")],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.assertEqual(p.returncode, 0, p.stdout)
        m3, again = weights_format.read(self.path("again.bin"), widen=False)
        self.assertEqual([e["name"] for e in m3["tensors"]], [e["name"] for e in m2["tensors"]])
        self.assertEqual({e["name"]: e["dtype"] for e in m3["tensors"]}, d2)
        for name, a in converted.items():
            if d2[name] == "i8":
                np.testing.assert_array_equal(a.q, again[name].q, err_msg=name)
            else:
                np.testing.assert_array_equal(a, again[name], err_msg=name)
        p = subprocess.run([sys.executable, os.path.join(helpers.PYTHON_DIR, "tools", "int8_from_weights.py"),
                            self.path("nothing.bin"), "--out", self.path("x.bin")],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.assertEqual(p.returncode, 1)
        self.assertIn("nothing.bin", p.stdout)

    def test_plain_and_deltas_encoders(self):
        plain = self.path("plain.pth")
        torch.save(dict(self.enc_sd, **{"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)}), plain)
        rc, out = self.export(encoder=plain, out="plain.bin")
        self.assertEqual(rc, 0, out)
        _, deltas = helpers.make_encoder_state("resnet18", "deltas_mlp")
        path = self.path("deltas.pth")
        torch.save(deltas, path)
        rc, out = self.export(encoder=path, out="deltas.bin")
        self.assertEqual(rc, 0, out)
        meta, t = weights_format.read(self.path("deltas.bin"))
        self.assertEqual(meta["encoder"]["head"], "deltas_mlp")
        self.assertEqual(list(t["encoder.fc.2.weight"].shape), [512, 512])

    def test_key_and_shape_errors_are_all_listed(self):
        dec = dict(self.decoder)
        del dec["model.mid_modules.0.blocks.1.block.1.bias"]
        del dec["out_std"]
        dec["model.extra_head.weight"] = torch.zeros(3, 4)
        dec["model.up_modules.0.2.conv.bias"] = torch.zeros(31)
        bad = self.path("bad_agent.pth")
        helpers.save_agent(bad, dec)
        rc, out = helpers.run_export("--agent", bad, "--encoder", self.moco,
                                     "--out", self.path("bad.bin"))
        self.assertEqual(rc, 1, out)
        self.assertIn("missing keys (2)", out)
        self.assertIn("model.mid_modules.0.blocks.1.block.1.bias  expected shape [32]", out)
        self.assertIn("out_std  expected shape [56]", out)
        self.assertIn("unexpected keys (1)", out)
        self.assertIn("model.extra_head.weight  shape [3, 4]", out)
        self.assertIn("mis-shaped keys (1)", out)
        self.assertIn("model.up_modules.0.2.conv.bias  expected [16], got [31]", out)
        self.assertFalse(os.path.exists(self.path("bad.bin")))

    def test_encoder_errors(self):
        sd = dict(self.enc_sd)
        del sd["layer4.1.bn2.running_var"]
        sd["layer1.0.conv1.weight"] = torch.zeros(64, 64, 1, 1)
        path = self.path("bad_enc.pth")
        torch.save(sd, path)
        rc, out = self.export(encoder=path, out="bad_enc.bin")
        self.assertEqual(rc, 1, out)
        self.assertIn("layer4.1.bn2.running_var  expected shape [512]", out)
        self.assertIn("layer1.0.conv1.weight  expected [64, 64, 3, 3], got [64, 64, 1, 1]", out)

    def test_stats_must_agree(self):
        stats = helpers.make_stats()
        stats["inp_mean"] = stats["inp_mean"] + 0.5
        path = self.path("other_stats.pkl")
        helpers.save_stats(path, stats)
        rc, out = helpers.run_export("--agent", self.agent, "--stats", path, "--encoder", self.moco,
                                     "--out", self.path("s.bin"))
        self.assertEqual(rc, 1, out)
        self.assertIn("inp_mean disagrees", out)

    def test_config_is_checked(self):
        cfg = self.path("wrong.yaml")
        helpers.write_config(cfg, extra="    kernel_size: 5\n")
        rc, out = helpers.run_export("--agent", self.agent, "--config", cfg, "--encoder", self.moco,
                                     "--out", self.path("c.bin"))
        self.assertEqual(rc, 1, out)
        self.assertIn("unet.kernel_size is 5, the checkpoint has 3", out)
        helpers.write_config(cfg, n_groups=5)  # 16 channels are not divisible into 5 groups
        rc, out = helpers.run_export("--agent", self.agent, "--config", cfg, "--encoder", self.moco,
                                     "--out", self.path("c.bin"))
        self.assertEqual(rc, 1, out)
        self.assertIn("cannot be built", out)

    def test_help_mentions_every_option(self):
        rc, out = helpers.run_export("--help")
        self.assertEqual(rc, 0)
        for opt in ("--agent", "--stats", "--config", "--encoder", "--out", "--dtype", "--task",
                    "--name", "--execute_steps", "--scheduler-steps", "n_groups"):
            self.assertIn(opt, out)


if __name__ == "__main__":
    unittest.main()
