"""ChunkExecutor tick by tick with the calls' Futures resolved by hand, so "late" and "on time"
are exact (the cases of tests/chunk_executor_test.cc, for the Python twin); and the parts of the
client that need no server (requests, token files, the health codec, the LeRobot conversions)."""
import math
import tempfile
import threading
import time
import unittest
from concurrent.futures import Future

import grpc
import numpy as np

from diffclone_client import ChunkExecutor, PolicyError, read_token_file, resolve_continuation
from diffclone_client.channel import decode_health_response, encode_health_request
from diffclone_client.executor import BLEND, CHUNK, HOLD, OVERRUN
from diffclone_client.lerobot import to_rgb8
from diffclone_client.observation import make_request
from diffclone_client.results import ActResult, Chunk, Timings

HORIZON, DIM = 16, 2


def make_result(base: float) -> ActResult:
    """A chunk whose row r holds (base + r, -(base + r)): the value says chunk and row."""
    rows = np.arange(HORIZON, dtype=np.float32) + base
    actions = np.stack([rows, -rows], axis=1)
    chunk = Chunk(actions, 8, 0, 0, "ddim", 10, "pour", "1", 1, Timings(), 0, 0)
    return ActResult([chunk], latency_ms=5.0)


def resolved(base: float) -> Future:
    f: Future = Future()
    f.set_result(make_result(base))
    return f


def failed(message: str) -> Future:
    f: Future = Future()
    f.set_exception(PolicyError(grpc.StatusCode.UNAVAILABLE, message))
    return f


class ChunkExecutorTest(unittest.TestCase):
    def test_runs_execute_steps_then_enters_the_next_chunk_at_the_current_tick(self):
        e = ChunkExecutor(execute_steps=8, ask_ahead_steps=3)
        self.assertTrue(e.wants_observation(0))
        e.submit_future(0, resolved(100))
        for tick in range(8):
            if tick == 5:  # Three rows of the eight left: ask now.
                self.assertTrue(e.wants_observation(tick))
                e.submit_future(tick, resolved(200))
            else:
                self.assertFalse(e.wants_observation(tick), tick)
            t = e.tick(tick)
            self.assertEqual(t.source, CHUNK)
            self.assertEqual(list(t.target), [100 + tick, -(100 + tick)])
        for tick in range(8, 16):  # From the chunk observed at tick 5, rows 3..10.
            t = e.tick(tick)
            self.assertEqual((t.chunk, t.row, t.target[0]), (1, tick - 5, 200 + tick - 5))
        self.assertEqual(e.chunks_received, 2)

    def test_follows_the_chunk_past_execute_steps_when_late_then_holds(self):
        e = ChunkExecutor(execute_steps=8, ask_ahead_steps=0)
        e.submit_future(0, resolved(0))
        for tick in range(8):
            self.assertEqual(e.tick(tick).source, CHUNK)
        self.assertTrue(e.wants_observation(8))
        late: Future = Future()
        e.submit_future(8, late)
        for tick in range(8, 16):
            t = e.tick(tick)
            self.assertEqual((t.source, t.target[0]), (OVERRUN, tick))
        held = e.tick(16)
        self.assertEqual(held.source, HOLD)
        self.assertIsNone(held.target)
        self.assertFalse(e.wants_observation(17))  # The call is still out.
        late.set_result(make_result(500))  # Arrives at tick 18: entered at row 10.
        t = e.tick(18)
        self.assertEqual((t.source, t.row, t.target[0]), (CHUNK, 10, 510))
        self.assertIsNotNone(t.call_latency_ms)
        for tick in range(19, 24):  # Its execute_steps from row 10, capped: rows 10..15.
            self.assertEqual(e.tick(tick).source, CHUNK)
        self.assertEqual(e.tick(24).source, HOLD)

    def test_drops_a_chunk_whose_whole_horizon_is_in_the_past(self):
        e = ChunkExecutor(execute_steps=8)
        e.submit_future(0, resolved(0))
        self.assertEqual(e.tick(40).source, HOLD)
        self.assertEqual(e.chunks_received, 1)
        self.assertTrue(e.wants_observation(41))

    def test_waits_for_the_chunk_when_given_a_wait(self):
        e = ChunkExecutor(execute_steps=8)
        f: Future = Future()
        e.submit_future(0, f)
        threading.Timer(0.02, lambda: f.set_result(make_result(7))).start()
        self.assertEqual(e.tick(0, wait=math.inf).target[0], 7)

    def test_reports_a_failed_call_and_asks_again(self):
        e = ChunkExecutor(execute_steps=8)
        e.submit_future(0, failed("server gone"))
        t = e.tick(0)
        self.assertEqual(t.call_error.code, grpc.StatusCode.UNAVAILABLE)
        self.assertEqual(t.source, HOLD)
        self.assertTrue(e.wants_observation(1))
        e.submit_future(1, failed("still gone"))  # With a wait, the error is tick()'s.
        with self.assertRaises(PolicyError) as caught:
            e.tick(1, wait=math.inf)
        self.assertIn("still gone", caught.exception.message)

    def test_blends_linearly_from_the_old_chunk_to_the_new(self):
        e = ChunkExecutor(execute_steps=8, ask_ahead_steps=0, continuation="blend", blend_steps=3)
        e.submit_future(0, resolved(0))
        for tick in range(8):
            e.tick(tick)
        e.submit_future(8, resolved(1000))
        for i in range(3):  # Weights 1/4, 2/4, 3/4 of the new chunk's row.
            t = e.tick(8 + i)
            w = (i + 1) / 4
            self.assertEqual(t.source, BLEND)
            self.assertAlmostEqual(t.target[0], (1 - w) * (8 + i) + w * (1000 + i))
        t = e.tick(11)
        self.assertEqual((t.source, t.target[0]), (CHUNK, 1003))

    def test_adapts_the_ask_ahead_to_the_measured_latency(self):
        e = ChunkExecutor(execute_steps=8, ask_ahead_steps=-1, tick_period=0.01)
        self.assertEqual(e.ask_ahead_steps, 2)  # Before any latency is known.
        e.submit_future(0, resolved(0), started=time.perf_counter() - 0.035)
        e.tick(0)
        # 35 ms is 4 ticks, plus the tick that picks the answer up.
        self.assertEqual(e.ask_ahead_steps, 5)
        self.assertFalse(e.wants_observation(2))
        self.assertTrue(e.wants_observation(3))

    def test_prefix_is_the_current_chunks_rows_that_run_during_the_call(self):
        e = ChunkExecutor(execute_steps=8, ask_ahead_steps=3, continuation="inpaint",
                          soft_overlap_steps=2)
        self.assertEqual(e.prefix_for(0).rows, 0)  # No chunk yet.
        e.submit_future(0, resolved(100))
        for tick in range(5):
            e.tick(tick)
        self.assertTrue(e.wants_observation(5))
        p = e.prefix_for(5)  # Rows 5, 6, 7 run before the switch at tick 8; 8 and 9 guide.
        self.assertEqual((p.rows, p.soft_rows, p.actions.shape), (5, 2, (5, DIM)))
        np.testing.assert_array_equal(p.actions[:, 0], 105 + np.arange(5))
        every = ChunkExecutor(execute_steps=8, ask_ahead_steps=3, continuation="inpaint",
                              soft_overlap_steps=-1)
        every.submit_future(0, resolved(0))
        every.tick(0)
        self.assertEqual((every.prefix_for(5).rows, every.prefix_for(5).soft_rows),
                         (HORIZON - 5, HORIZON - 8))
        none = ChunkExecutor(execute_steps=8, ask_ahead_steps=3, continuation="none")
        none.submit_future(0, resolved(0))
        none.tick(0)
        self.assertEqual(none.prefix_for(5).rows, 0)

    def test_refuses_options_that_make_no_sense(self):
        for kwargs, field in [({"execute_steps": -1}, "execute_steps"),
                              ({"ask_ahead_steps": -2}, "ask_ahead_steps"),
                              ({"ask_ahead_steps": -1, "tick_period": 0}, "tick_period"),
                              ({"continuation": "blend", "blend_steps": 0}, "blend_steps"),
                              ({"soft_overlap_steps": -2}, "soft_overlap_steps"),
                              ({"continuation": "smooth"}, "continuation"),
                              ({"transport": "udp"}, "transport")]:
            with self.assertRaises(PolicyError) as caught:
                ChunkExecutor(**kwargs)
            self.assertEqual(caught.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
            self.assertIn(field, caught.exception.message)

    def test_continuation_resolves_against_the_model(self):
        self.assertEqual(resolve_continuation("auto", True), "inpaint")
        self.assertEqual(resolve_continuation("auto", False), "none")
        self.assertEqual(resolve_continuation("blend", False), "blend")
        with self.assertRaisesRegex(PolicyError, "inpaint, but the model cannot"):
            resolve_continuation("inpaint", False)

    def test_reset_forgets_chunks(self):
        e = ChunkExecutor(execute_steps=8)
        e.submit_future(0, resolved(0))
        e.tick(0)
        e.reset()
        self.assertEqual((e.chunks_received, e.tick(1).source), (0, HOLD))
        self.assertTrue(e.wants_observation(1))


class OfflineTest(unittest.TestCase):
    def test_requests_carry_what_was_given(self):
        image = np.zeros((4, 6, 3), np.uint8)
        r = make_request(image, [0.0] * 7, scheduler="DDIM", steps=10, seed=3,
                         prefix_actions=np.ones((2, 7)), soft_overlap_steps=1)
        self.assertEqual((r.observation.image_width, r.observation.image_height), (6, 4))
        self.assertEqual(len(r.observation.image), 4 * 6 * 3)
        self.assertEqual((r.num_inference_steps, r.seed, r.soft_overlap_steps), (10, 3, 1))
        self.assertEqual(len(r.prefix_actions), 14)
        jpeg = make_request(b"\xff\xd8jpeg", [0.0] * 7)
        self.assertEqual((jpeg.observation.image_width, jpeg.observation.image), (0, b"\xff\xd8jpeg"))
        self.assertFalse(jpeg.HasField("seed"))

    def test_bad_arguments_are_refused_locally_as_policy_errors(self):
        for kwargs, field in [({"image": np.zeros((4, 6), np.uint8)}, "image"),
                              ({"image": np.zeros((4, 6, 3), np.float32)}, "image"),
                              ({"image": b""}, "image"),
                              ({"joints": [[0.0] * 7]}, "joints"),
                              ({"scheduler": "euler"}, "scheduler"),
                              ({"seed": -1}, "seed"),
                              ({"prefix_actions": np.ones(7)}, "prefix_actions"),
                              ({"embedding": [0.0]}, "embedding")]:
            args = {"image": np.zeros((4, 6, 3), np.uint8), "joints": [0.0] * 7, **kwargs}
            with self.assertRaises(PolicyError) as caught:
                make_request(args.pop("image"), args.pop("joints"), **args)
            self.assertEqual(caught.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
            self.assertIn(field, caught.exception.message)

    def test_token_files(self):
        with tempfile.TemporaryDirectory() as d:
            def token(text):
                path = f"{d}/t"
                with open(path, "w") as f:
                    f.write(text)
                return read_token_file(path)
            self.assertEqual(token("# mine\nrobot-1 abcdefabcdefabcdef\n"), "abcdefabcdefabcdef")
            self.assertEqual(token("abcdefabcdefabcdef"), "abcdefabcdefabcdef")
            for bad, why in [("a b c\n", "3 words"), ("x\ny\n", "more than one token"),
                             ("# none\n", "holds no token")]:
                with self.assertRaisesRegex(PolicyError, why):
                    token(bad)
            with self.assertRaisesRegex(PolicyError, "token_file"):
                read_token_file(f"{d}/missing")

    def test_health_messages(self):
        self.assertEqual(encode_health_request("diffclone.v1.Policy"),
                         b"\x0a\x13diffclone.v1.Policy")
        self.assertEqual(decode_health_response(b"\x08\x01"), "SERVING")
        self.assertEqual(decode_health_response(b""), "UNKNOWN")
        self.assertEqual(decode_health_response(b"\x12\x01x\x08\x02"), "NOT_SERVING")

    def test_lerobot_images_become_rgb8(self):
        chw = np.zeros((1, 3, 4, 6), np.float32)
        chw[0, 0] = 1.0
        rgb = to_rgb8(chw)
        self.assertEqual((rgb.shape, rgb.dtype), ((4, 6, 3), np.uint8))
        self.assertEqual(list(rgb[0, 0]), [255, 0, 0])
        self.assertIs(to_rgb8(np.zeros((4, 6, 3), np.uint8)).dtype, np.dtype(np.uint8))


if __name__ == "__main__":
    unittest.main()
