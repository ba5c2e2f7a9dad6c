"""The examples pour one episode: examples/python/pour.py and minimal_pour.py drive the
simulated Panda's RobotBridge (lockstep, 300 steps) through a server with models/pour.bin, to
the episode's end, without errors."""
import json
import os
import subprocess
import sys
import unittest

import harness

EXAMPLES = harness.SOURCE_DIR / "examples" / "python"


class ExampleTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.server = harness.start_server(harness.POUR_MODEL)

    @classmethod
    def tearDownClass(cls):
        cls.server.stop()

    def test_pour_py_runs_the_episode_to_its_end(self):
        bridge = harness.start_bridge(horizon=300)
        try:
            out = subprocess.run([sys.executable, str(EXAMPLES / "pour.py"), "--server",
                                  self.server.target, "--bridge", bridge.target],
                                 capture_output=True, text=True, timeout=120)
            self.assertEqual(out.returncode, 0, out.stdout + out.stderr)
            self.assertEqual(bridge.wait(30), 0, bridge.output())
        finally:
            bridge.stop()
        report = json.loads(out.stdout.splitlines()[0])
        self.assertTrue(report["ended_by_bridge"], report)
        self.assertIn("over: reward", report["reason"])
        self.assertIn("after 300 steps", report["reason"])
        # The episode's 300 steps, plus any the loop sent before it saw the session end.
        self.assertGreaterEqual(report["targets_received"], 300)
        self.assertEqual(report["call_errors"], 0, report["first_errors"])
        self.assertEqual(report["continuation"], "inpaint")
        self.assertGreaterEqual(report["chunks"], 15)
        self.assertGreaterEqual(report["loop"]["ticks"], 300)
        self.assertIn("tick work p99", out.stderr)
        print(f"\npour.py: {out.stderr.strip()}", file=sys.stderr)

    def test_minimal_pour_runs_the_episode_to_its_end(self):
        bridge = harness.start_bridge(horizon=300)
        try:
            env = {**os.environ, "DIFFCLONE_SERVER": self.server.target,
                   "DIFFCLONE_BRIDGE": bridge.target}
            out = subprocess.run([sys.executable, str(EXAMPLES / "minimal_pour.py")],
                                 capture_output=True, text=True, timeout=120, env=env)
            self.assertEqual(out.returncode, 0, out.stdout + out.stderr)
            self.assertEqual(bridge.wait(30), 0, bridge.output())
        finally:
            bridge.stop()
        self.assertIn("over: reward", out.stdout)
        self.assertIn("after 300 steps", out.stdout)


if __name__ == "__main__":
    unittest.main()
