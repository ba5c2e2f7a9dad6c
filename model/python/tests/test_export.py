"""export.py run as a user would: a good export, and the failures it must report."""
import os
import tempfile
import unittest

import numpy as np
import torch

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
        rc, out = self.export("--dtype", "int8", out="int8.bin")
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
        # --int8-keep: the named parts stay bf16.
        rc, out = self.export("--dtype", "int8", "--int8-keep", "final_conv", out="keep.bin")
        self.assertEqual(rc, 0, out)
        meta, _ = weights_format.read(self.path("keep.bin"))
        kept = {e["name"]: e["dtype"] for e in meta["tensors"] if e["name"].startswith("unet.final_conv")
                and e["name"].endswith("weight") and len(e["shape"]) >= 2}
        self.assertTrue(kept)
        self.assertEqual(set(kept.values()), {"bf16"})
        rc, out = helpers.run_export("--bc", self.agent, "--encoder", "none", "--dtype", "int8",
                                     "--out", self.path("bc_int8.bin"))
        self.assertEqual(rc, 2)
        self.assertIn("--dtype int8", out)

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
