"""The tensors-only unpickler: loads DiffClone's stats pickle, refuses anything executable."""
import io
import os
import pickle
import tempfile
import unittest

import torch

from diffclone_ref import safe_load
from tests import helpers


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class SafeLoadTest(unittest.TestCase):
    def setUp(self):
        self.dir = tempfile.TemporaryDirectory()
        self.marker = os.path.join(self.dir.name, "pwned")

    def tearDown(self):
        self.dir.cleanup()

    def test_loads_tensor_dicts(self):
        stats = helpers.make_stats()
        stats["half"] = torch.arange(6, dtype=torch.float16).reshape(2, 3).t()  # non-contiguous
        stats["param"] = torch.nn.Parameter(torch.ones(2))
        stats["meta"] = {"n": 3, "names": ["a", "b"], "ok": True}
        got = safe_load.TensorOnlyUnpickler(io.BytesIO(pickle.dumps(stats))).load()
        for k in ("inp_mean", "out_std", "half", "param"):
            torch.testing.assert_close(got[k], stats[k], rtol=0, atol=0)
        self.assertEqual(got["meta"], stats["meta"])

    def test_refuses_os_system_without_running_it(self):
        data = pickle.dumps({"inp_mean": torch.zeros(2), "x": _Evil(self.marker)})
        with self.assertRaisesRegex(safe_load.UnsafePickleError, r"posix\.system|os\.system"):
            safe_load.TensorOnlyUnpickler(io.BytesIO(data)).load()
        self.assertFalse(os.path.exists(self.marker))
        # Sanity: the payload really is live with an unrestricted loader.
        pickle.loads(data)
        self.assertTrue(os.path.exists(self.marker))

    def test_refuses_payload_hidden_in_storage_bytes(self):
        # torch.storage._load_from_bytes would torch.load() these bytes without restriction.
        inner = pickle.dumps(_Evil(self.marker), protocol=2)

        class Smuggle:
            def __reduce__(self):
                return (torch.storage._load_from_bytes, (inner,))
        data = pickle.dumps({"inp_mean": Smuggle()})
        with self.assertRaises(pickle.UnpicklingError):
            safe_load.TensorOnlyUnpickler(io.BytesIO(data)).load()
        self.assertFalse(os.path.exists(self.marker))

    def test_refuses_other_globals(self):
        import numpy as np
        with self.assertRaisesRegex(safe_load.UnsafePickleError, "numpy"):
            safe_load.TensorOnlyUnpickler(io.BytesIO(pickle.dumps(np.zeros(2)))).load()

    def test_exporter_refuses_malicious_agent(self):
        agent = os.path.join(self.dir.name, "Agent.pth")
        torch.save({"epoch": 1, "decoder": {"x": _Evil(self.marker)}}, agent)  # a zip checkpoint
        rc, out = helpers.run_export("--agent", agent, "--encoder", "none",
                                     "--out", os.path.join(self.dir.name, "m.bin"))
        self.assertEqual(rc, 1, out)
        self.assertIn("weights-only", out)
        self.assertFalse(os.path.exists(self.marker))

    def test_exporter_refuses_malicious_stats(self):
        agent = os.path.join(self.dir.name, "Agent.pth")
        stats = os.path.join(self.dir.name, "policy_stats.pkl")
        helpers.save_agent(agent, helpers.make_decoder_state())
        with open(stats, "wb") as f:
            pickle.dump({"inp_mean": _Evil(self.marker)}, f)
        rc, out = helpers.run_export("--agent", agent, "--stats", stats, "--encoder", "none",
                                     "--embedding-dim", "512",
                                     "--out", os.path.join(self.dir.name, "m.bin"))
        self.assertNotEqual(rc, 0)
        self.assertIn("system", out)
        self.assertFalse(os.path.exists(self.marker))
        self.assertFalse(os.path.exists(os.path.join(self.dir.name, "m.bin")))


if __name__ == "__main__":
    unittest.main()


class TorchFileTest(unittest.TestCase):
    """Agent.pth from a real training run holds Adam's state, with floats that PyTorch 1.13's
    weights-only unpickler rejects; the restricted fallback reads it and still runs nothing."""

    def setUp(self):
        self.dir = tempfile.TemporaryDirectory()
        self.path = os.path.join(self.dir.name, "Agent.pth")
        self.marker = os.path.join(self.dir.name, "pwned")

    def tearDown(self):
        self.dir.cleanup()

    def test_a_checkpoint_with_a_real_optimizer_state_loads(self):
        model = torch.nn.Linear(3, 2)
        opt = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=1e-6)
        model(torch.randn(4, 3)).sum().backward()
        opt.step()
        torch.save({"epoch": 3, "optimizer": opt.state_dict(), "decoder": model.state_dict()},
                   self.path)
        loaded = safe_load.load_torch_file(self.path)
        self.assertEqual(loaded["epoch"], 3)
        self.assertEqual(loaded["optimizer"]["param_groups"][0]["betas"], (0.9, 0.999))
        self.assertTrue(torch.equal(loaded["decoder"]["weight"], model.weight.detach()))

    def test_code_behind_a_float_is_still_refused(self):
        # The float sends the file down the restricted path before the global is reached.
        torch.save({"lr": 1.5, "x": _Evil(self.marker)}, self.path)
        with self.assertRaisesRegex(safe_load.UnsafePickleError, "posix.system"):
            safe_load.load_torch_file(self.path)
        self.assertFalse(os.path.exists(self.marker))

    def test_code_alone_is_refused_by_the_weights_only_loader(self):
        torch.save({"x": _Evil(self.marker)}, self.path)
        with self.assertRaises(pickle.UnpicklingError):
            safe_load.load_torch_file(self.path)
        self.assertFalse(os.path.exists(self.marker))
