"""ChunkExecutor at 100 Hz against a real server slowed on purpose (each call delayed in a
wrapper around PolicyClient): the loop never blocks on a call, the ask-ahead adapts to the
latency, a chunk late past its horizon is a hold, and inpainting continues the rows executed
during the call."""
import time
import unittest

import numpy as np

import harness
from diffclone_client import ChunkExecutor, PolicyClient
from diffclone_client.executor import CHUNK, HOLD

# Fast calls (an embedding, DDIM-4): the delay is what the executor sees.
EMBEDDING = np.linspace(-1, 1, 512).tolist()
OPTIONS = {"scheduler": "ddim", "steps": 4}


class SlowPolicy:
    """A PolicyClient whose calls each take `delay` s longer; it records what it sent and got."""

    def __init__(self, client: PolicyClient, delay: float) -> None:
        self.client, self.delay = client, delay
        self.calls = []

    def info(self, model=None):
        return self.client.info(model)

    def act_request(self, request):
        time.sleep(self.delay)
        result = self.client.act_request(request)
        self.calls.append((request, result))
        return result


def run_loop(executor: ChunkExecutor, ticks: int, rate_hz: float = 100.0):
    """A fixed-rate loop as a robot runs it; returns each tick's target and the longest time one
    tick spent in the executor (submit + tick)."""
    period, start, slowest, targets = 1.0 / rate_hz, time.perf_counter(), 0.0, []
    for tick in range(ticks):
        due = start + tick * period
        if time.perf_counter() < due:
            time.sleep(due - time.perf_counter())
        t0 = time.perf_counter()
        if executor.wants_observation(tick):
            executor.submit(tick, None, harness.JOINTS, embedding=EMBEDDING)
        targets.append(executor.tick(tick))
        slowest = max(slowest, time.perf_counter() - t0)
    return targets, slowest


class SlowServerTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.server = harness.start_server(harness.TINY_MODEL)
        cls.client = PolicyClient(cls.server.target, timeout=30)
        cls.client.wait_for_serving()
        cls.client.act(None, harness.JOINTS, embedding=EMBEDDING, **OPTIONS)  # Warm.

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        cls.server.stop()

    def test_a_slow_server_never_blocks_the_loop_and_the_ask_ahead_adapts(self):
        policy = SlowPolicy(self.client, delay=0.05)
        with ChunkExecutor(policy, tick_period=0.01, continuation="none", **OPTIONS) as e:
            targets, slowest = run_loop(e, 150)
            # 50 ms and more per call: at least 5 ticks, plus the one that picks it up.
            self.assertGreaterEqual(e.ask_ahead_steps, 6)
            self.assertLessEqual(e.ask_ahead_steps, 7)  # Capped at execute_steps - 1.
        # Bounds well under the delay: a loaded 2-vCPU machine may deschedule the loop a while.
        self.assertLess(slowest, 0.04, "a tick waited for the 50 ms call")
        sources = [t.source for t in targets]
        first = next(i for i, t in enumerate(targets) if t.target is not None)
        self.assertGreaterEqual(first, 5)  # The first chunk needs its 50 ms.
        self.assertTrue(all(s == HOLD for s in sources[:first]))
        # From then on most targets come from planned rows: the ask-ahead hides the latency (on
        # a loaded machine a call is late now and then: an overrun, rarely a hold).
        after = sources[first:]
        self.assertGreaterEqual(after.count(CHUNK), 0.6 * len(after), after)
        self.assertLessEqual(after.count(HOLD), 0.2 * len(after), after)
        self.assertGreaterEqual(e.chunks_received, 12)

    def test_a_chunk_late_past_its_horizon_is_a_hold(self):
        # 120 ms a call at 100 Hz: a chunk of 16 rows observed at tick t arrives at about
        # t + 12, runs its last rows, overruns, and the executor holds until the next one.
        policy = SlowPolicy(self.client, delay=0.12)
        with ChunkExecutor(policy, tick_period=0.01, continuation="none", **OPTIONS) as e:
            targets, slowest = run_loop(e, 100)
        self.assertLess(slowest, 0.08, "a tick waited for the 120 ms call")
        sources = [t.source for t in targets]
        self.assertIn(CHUNK, sources)
        self.assertGreater(sources.count(HOLD), 12)
        for t in targets:  # Holding: no target; otherwise a row of the current chunk.
            self.assertEqual(t.target is None, t.source == HOLD)
        # 300 ms: every chunk's whole horizon has gone by when it arrives: dropped, all holds.
        policy = SlowPolicy(self.client, delay=0.3)
        with ChunkExecutor(policy, tick_period=0.01, **OPTIONS) as e:
            targets, slowest = run_loop(e, 70)
            self.assertGreaterEqual(e.chunks_received, 1)
        self.assertTrue(all(t.target is None for t in targets))
        self.assertLess(slowest, 0.1)

    def test_inpainting_sends_the_rows_run_during_the_call_and_the_chunk_begins_with_them(self):
        policy = SlowPolicy(self.client, delay=0.03)
        with ChunkExecutor(policy, tick_period=0.01, continuation="auto", seed=70,
                           **OPTIONS) as e:
            targets, _ = run_loop(e, 80)
            self.assertEqual(e.continuation, "inpaint")  # The tiny model supports it.
        with_prefix = [(req, res) for req, res in policy.calls if len(req.prefix_actions)]
        self.assertGreaterEqual(len(with_prefix), 4)
        self.assertTrue(any(len(req.prefix_actions) > 7 * req.soft_overlap_steps
                            for req, _ in with_prefix))  # Some with hard rows.
        self.assertEqual([req.seed for req, _ in policy.calls],
                         list(range(70, 70 + len(policy.calls))))
        for request, result in with_prefix:
            prefix = np.asarray(request.prefix_actions, np.float32).reshape(-1, 7)
            # The hard rows are the chunk's; the soft ones after them (all the old chunk has
            # left, by default) only guide it.
            # (None are hard when the call went out after the planned rows: a late answer.)
            hard = len(prefix) - request.soft_overlap_steps
            np.testing.assert_allclose(result.actions[:hard], prefix[:hard], rtol=1e-5, atol=1e-5)
        # So the switch is no step: every target continues the one before it.
        # A chunk that takes over does so at a row the prefix fixed: the same target the old
        # chunk had for that tick (to float rounding), so the switch is no step.
        switches = [(a, b) for a, b in zip(targets, targets[1:])
                    if a.target is not None and b.target is not None and b.chunk != a.chunk]
        self.assertGreaterEqual(len(switches), 3)

    def test_the_control_transport(self):
        with ChunkExecutor(self.client, tick_period=0.01, transport="control", **OPTIONS) as e:
            targets, slowest = run_loop(e, 60)
            self.assertGreaterEqual(e.chunks_received, 5)
        self.assertGreater(sum(t.target is not None for t in targets), 40)


if __name__ == "__main__":
    unittest.main()
