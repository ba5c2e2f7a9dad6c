"""PolicyClient against a real diffclone_server on loopback (the tiny test model): the same
chunks as diffclone_infer, Control in order, every server error as a PolicyError with its
message, prefix_actions, TLS with a client certificate and a bearer token."""
import io
import json
import subprocess
import time
import unittest

import grpc
import numpy as np
from PIL import Image

import harness
from diffclone_client import LeRobotPolicy, PolicyClient, PolicyError, TlsOptions

STEPS = {"scheduler": "ddim", "steps": 10}


def max_relative_error(actual, expected) -> float:
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    return float(np.max(np.abs(actual - expected)) / max(np.max(np.abs(expected)), 1e-12))


class ServerTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.server = harness.start_server(harness.TINY_MODEL, harness.SCOOP_MODEL)
        cls.client = PolicyClient(cls.server.target, timeout=30)
        cls.client.wait_for_serving()
        cls.jpeg = harness.PHOTO.read_bytes()

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        cls.server.stop()

    def act(self, **kwargs):
        return self.client.act(kwargs.pop("image", self.jpeg), kwargs.pop("joints", harness.JOINTS),
                               **{**STEPS, **kwargs})

    def test_act_with_a_seed_equals_diffclone_infer(self):
        r = self.act(seed=11, timestamp_ns=123456789)
        self.assertEqual((r.actions.shape, r.actions.dtype), ((16, 7), np.float32))
        c = r.chunks[0]
        self.assertEqual((c.seed, c.model, c.scheduler, c.num_inference_steps, c.execute_steps),
                         (11, "pour", "ddim", 10, 8))
        self.assertEqual((c.batch_size, c.observation_timestamp_ns), (1, 123456789))
        self.assertGreater(c.timings.denoise_ms, 0)
        self.assertGreaterEqual(c.timings.total_ms, c.timings.denoise_ms)
        self.assertGreaterEqual(r.latency_ms, c.timings.total_ms)
        out = subprocess.run([harness.binary("model/diffclone_infer"), "--weights",
                              str(harness.TINY_MODEL), "--image", str(harness.PHOTO), "--joints",
                              ",".join(map(str, harness.JOINTS)), "--scheduler", "ddim",
                              "--steps", "10", "--seed", "11"],
                             capture_output=True, text=True, check=True).stdout
        expected = np.asarray(json.loads(out)["actions"], np.float32)
        self.assertLessEqual(max_relative_error(r.actions, expected), 1e-5)

    def test_a_raw_array_is_the_same_image_as_its_png(self):
        rgb = np.asarray(Image.open(io.BytesIO(self.jpeg)).convert("RGB"))
        png = io.BytesIO()
        Image.fromarray(rgb).save(png, format="PNG")
        raw = self.act(image=rgb, seed=5)
        encoded = self.act(image=png.getvalue(), seed=5)
        self.assertLessEqual(max_relative_error(raw.actions, encoded.actions), 1e-6)

    def test_samples_and_models(self):
        r = self.act(seed=100, num_samples=3)
        self.assertEqual(r.samples.shape, (3, 16, 7))
        self.assertEqual([c.seed for c in r.chunks], [100, 101, 102])
        alone = self.act(seed=101)
        self.assertLessEqual(max_relative_error(r.samples[1], alone.actions), 1e-5)
        self.assertEqual(self.client.health(), "SERVING")
        self.assertEqual([m.name for m in self.client.models()], ["pour", "scoop"])
        info = self.client.info()
        self.assertEqual((info.name, info.is_default, info.horizon, info.joint_dim),
                         ("pour", True, 16, 7))
        self.assertTrue(info.supports_prefix_actions)
        self.assertEqual(self.act(model="scoop", seed=1).model, "scoop")

    def test_prefix_actions_begin_the_chunk(self):
        previous = self.act(seed=3).actions
        prefix = previous[5:10]  # The rows a robot runs while the next chunk is computed.
        r = self.act(seed=4, prefix_actions=prefix)
        np.testing.assert_allclose(r.actions[:5], prefix, rtol=1e-5, atol=1e-5)
        independent = self.act(seed=4)
        self.assertGreater(np.max(np.abs(independent.actions[:5] - prefix)), 1e-3)
        soft = self.act(seed=4, prefix_actions=prefix, soft_overlap_steps=2)
        np.testing.assert_allclose(soft.actions[:3], prefix[:3], rtol=1e-5, atol=1e-5)

    def test_priority_and_a_generous_budget_are_served_with_the_steps_used(self):
        r = self.act(seed=5, steps=4, min_steps=2, priority=9, latency_budget_ms=60000,
                     queue_timeout_ms=60000)
        self.assertEqual(r.chunks[0].num_inference_steps, 4)  # Nothing needed shortening.

    def test_control_answers_in_order(self):
        seeds = [21, 22, 23, 24, 25]
        with self.client.control() as stream:
            futures = [stream.send(self.jpeg, harness.JOINTS, seed=s, **STEPS) for s in seeds[:2]]
            stream.observe(self.jpeg, harness.JOINTS)  # Counts in the order, no answer.
            futures += [stream.send(self.jpeg, harness.JOINTS, seed=s, **STEPS) for s in seeds[2:]]
            results = [f.result(timeout=60) for f in futures]
            self.assertEqual([r.request_index for r in results], [0, 1, 3, 4, 5])
            self.assertEqual([r.seed for r in results], seeds)
            asked = stream.ask(self.jpeg, harness.JOINTS, seed=9, **STEPS)
            self.assertEqual(asked.request_index, 6)
        self.assertLessEqual(max_relative_error(results[2].actions, self.act(seed=23).actions),
                             1e-5)

    def test_a_refused_control_request_ends_the_stream_and_the_next_send_reopens_it(self):
        with self.client.control() as stream:
            self.assertEqual(stream.ask(self.jpeg, harness.JOINTS, seed=1, **STEPS).request_index, 0)
            with self.assertRaises(PolicyError) as caught:
                stream.ask(self.jpeg, harness.JOINTS[:6], **STEPS)
            e = caught.exception
            self.assertEqual(e.code, grpc.StatusCode.INVALID_ARGUMENT)
            self.assertIn("request 1:", e.message)
            self.assertIn("observation.joint_positions: got 6 values", e.message)
            again = stream.ask(self.jpeg, harness.JOINTS, seed=1, **STEPS)
            self.assertEqual(again.request_index, 0)  # A new stream.

    def test_every_server_error_is_a_policy_error_with_its_message(self):
        cases = [
            (dict(joints=harness.JOINTS[:6]), grpc.StatusCode.INVALID_ARGUMENT,
             "observation.joint_positions: got 6 values, model 'pour' takes 7"),
            (dict(joints=[float("nan")] + harness.JOINTS[1:]), grpc.StatusCode.INVALID_ARGUMENT,
             "observation.joint_positions"),
            (dict(model="nope"), grpc.StatusCode.NOT_FOUND, "model: no model named 'nope'"),
            (dict(num_samples=65), grpc.StatusCode.INVALID_ARGUMENT, "num_samples: 65"),
            (dict(image=b"not an image"), grpc.StatusCode.INVALID_ARGUMENT, "observation.image"),
            (dict(image=self.jpeg[:len(self.jpeg) // 2]), grpc.StatusCode.INVALID_ARGUMENT,
             "observation.image"),
            (dict(eta=2.0), grpc.StatusCode.INVALID_ARGUMENT, "eta"),
            (dict(steps=1000), grpc.StatusCode.INVALID_ARGUMENT, "num_inference_steps"),
            (dict(prefix_actions=np.zeros((17, 7))), grpc.StatusCode.INVALID_ARGUMENT,
             "prefix_actions"),
            (dict(prefix_actions=np.zeros((2, 6))), grpc.StatusCode.INVALID_ARGUMENT,
             "prefix_actions"),
            (dict(prefix_actions=np.zeros((2, 7)), soft_overlap_steps=3),
             grpc.StatusCode.INVALID_ARGUMENT, "soft_overlap_steps"),
            (dict(initial_noise=np.zeros(5)), grpc.StatusCode.INVALID_ARGUMENT, "initial_noise"),
            (dict(timeout=0.001), grpc.StatusCode.DEADLINE_EXCEEDED, ""),
            (dict(priority=10), grpc.StatusCode.INVALID_ARGUMENT, "priority: 10"),
            (dict(steps=4, min_steps=5), grpc.StatusCode.INVALID_ARGUMENT,
             "min_inference_steps: 5"),
            # 100 U-Net passes in a millisecond: refused before any compute.
            (dict(scheduler="ddpm", steps=100, min_steps=100, latency_budget_ms=1),
             grpc.StatusCode.DEADLINE_EXCEEDED, "min_inference_steps"),
        ]
        for kwargs, code, message in cases:
            with self.subTest(kwargs=list(kwargs)):
                with self.assertRaises(PolicyError) as caught:
                    self.act(**kwargs)
                self.assertEqual(caught.exception.code, code, caught.exception)
                self.assertIn(message, caught.exception.message)
                self.assertIn(f"Act on {self.server.target}", str(caught.exception))
        with self.assertRaisesRegex(PolicyError, "NOT_FOUND.*no model named 'nope'"):
            self.client.info("nope")

    def test_an_unreachable_server_is_a_policy_error(self):
        client = PolicyClient("127.0.0.1:1", timeout=0.5)
        with self.assertRaises(PolicyError) as caught:
            client.act(self.jpeg, harness.JOINTS)
        self.assertIn(caught.exception.code,
                      (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED))

    def test_lerobot_policy_returns_one_action_per_call_from_the_chunk(self):
        rgb = np.asarray(Image.open(io.BytesIO(self.jpeg)).convert("RGB"))
        chw = np.transpose(rgb, (2, 0, 1)).astype(np.float32) / 255.0
        observation = {"observation.images.top": chw[None],
                       "observation.state": np.asarray([harness.JOINTS], np.float32)}
        policy = LeRobotPolicy(self.client, fps=100, lockstep=True, continuation="none",
                               execute_steps=8, seed=40, **STEPS)
        actions = [policy.select_action(observation) for _ in range(16)]
        self.assertEqual((actions[0].shape, actions[0].dtype), ((1, 7), np.float32))
        self.assertEqual(policy.executor.chunks_received, 2)  # Asked again after 8 ticks.
        first = self.client.act(rgb, harness.JOINTS, seed=40, **STEPS).actions
        np.testing.assert_allclose(np.concatenate(actions[:8]), first[:8], rtol=1e-5, atol=1e-6)
        policy.reset()
        self.assertEqual(policy.select_action({"observation.image": rgb,
                                               "observation.state": harness.JOINTS}).shape, (7,))
        policy.close()

    def test_lerobot_policy_does_not_block_after_the_first_chunk(self):
        policy = LeRobotPolicy(self.client, fps=100, **STEPS)
        observation = {"observation.image": self.jpeg, "observation.state": harness.JOINTS}
        policy.select_action(observation)  # Waits for the first chunk.
        slowest = 0.0
        for _ in range(60):
            start = time.perf_counter()
            policy.select_action(observation)
            slowest = max(slowest, time.perf_counter() - start)
            time.sleep(0.01)
        self.assertGreaterEqual(policy.executor.chunks_received, 3)
        self.assertLess(slowest, 0.02, "select_action waited for the server")
        policy.close()


class TlsAndTokenTest(unittest.TestCase):
    TOKEN = "3b7d01c4e8f2a6b9d3e7f1a5c9b2d6e0"

    @classmethod
    def setUpClass(cls):
        cls.dir = harness.TempDir()
        harness.make_pki(cls.dir.path)
        tokens = cls.dir.path / "tokens.txt"
        tokens.write_text(f"# the robots\nrobot-1 {cls.TOKEN}\n")
        (cls.dir.path / "robot.token").write_text(f"robot-1 {cls.TOKEN}\n")
        p = cls.dir.path
        cls.server = harness.start_server(harness.TINY_MODEL, extra=[
            "--tls_cert", str(p / "server.pem"), "--tls_key", str(p / "server.key"),
            "--tls_client_ca", str(p / "ca.pem"), "--auth_tokens", str(tokens)])
        cls.tls = TlsOptions(ca_file=str(p / "ca.pem"), cert_file=str(p / "client.pem"),
                             key_file=str(p / "client.key"))
        cls.target = f"localhost:{cls.server.port}"
        cls.jpeg = harness.PHOTO.read_bytes()

    @classmethod
    def tearDownClass(cls):
        cls.server.stop()
        cls.dir.cleanup()

    def test_mutual_tls_and_a_bearer_token(self):
        with PolicyClient(self.target, tls=self.tls, token=self.TOKEN, timeout=30) as client:
            client.wait_for_serving()
            r = client.act(self.jpeg, harness.JOINTS, seed=11, **STEPS)
            self.assertEqual(r.actions.shape, (16, 7))
            with client.control() as stream:
                self.assertEqual(stream.ask(self.jpeg, harness.JOINTS, **STEPS).request_index, 0)
        token_file = str(self.dir.path / "robot.token")
        with PolicyClient(self.target, tls=self.tls, token_file=token_file) as client:
            self.assertEqual(client.info().name, "pour")
        # The certificate names 127.0.0.1 too, and server_name overrides the name checked.
        named = TlsOptions(ca_file=self.tls.ca_file, cert_file=self.tls.cert_file,
                           key_file=self.tls.key_file, server_name="localhost")
        with PolicyClient(f"127.0.0.1:{self.server.port}", tls=named, token=self.TOKEN) as c:
            self.assertEqual(c.info().name, "pour")

    def test_a_missing_or_wrong_token_is_unauthenticated(self):
        for token, message in [(None, "authorization metadata: missing"),
                               ("0" * 32, "the bearer token is not valid on this server")]:
            with self.subTest(token=token), PolicyClient(self.target, tls=self.tls,
                                                         token=token) as client:
                self.assertEqual(client.health(), "SERVING")  # Health needs no token.
                with self.assertRaises(PolicyError) as caught:
                    client.act(self.jpeg, harness.JOINTS, **STEPS)
                self.assertEqual(caught.exception.code, grpc.StatusCode.UNAUTHENTICATED)
                self.assertIn(message, caught.exception.message)
                with self.assertRaisesRegex(PolicyError, "UNAUTHENTICATED"):
                    client.models()

    def test_without_tls_or_a_client_certificate_the_handshake_fails(self):
        ca_only = TlsOptions(ca_file=self.tls.ca_file)
        for tls in [None, ca_only]:
            with self.subTest(tls=tls), PolicyClient(self.target, tls=tls, token=self.TOKEN,
                                                     timeout=2) as client:
                with self.assertRaises(PolicyError) as caught:
                    client.info()
                self.assertEqual(caught.exception.code, grpc.StatusCode.UNAVAILABLE)

    def test_bad_tls_files_are_refused_naming_the_option(self):
        with self.assertRaisesRegex(PolicyError, "INVALID_ARGUMENT.*tls.ca_file"):
            PolicyClient(self.target, tls=TlsOptions(ca_file="/nonexistent.pem"))
        with self.assertRaisesRegex(PolicyError, "cert_file and key_file together"):
            PolicyClient(self.target, tls=TlsOptions(cert_file=self.tls.cert_file))


if __name__ == "__main__":
    unittest.main()
