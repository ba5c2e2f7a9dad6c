"""`pip install ./client/python` works offline: in a venv over Debian's python3-grpcio,
python3-protobuf and python3-numpy (--system-site-packages), with --no-index so that nothing
could be fetched, from a copy of the checkout's client/python and proto/ (the build step runs
protoc and leaves its build folder in the copy, not in the source tree). The installed package
then imports without PYTHONPATH and carries the generated stubs."""
import os
import shutil
import subprocess
import sys
import unittest

import harness


class InstallTest(unittest.TestCase):
    def test_pip_install_offline_into_a_venv(self):
        tmp = harness.TempDir()
        try:
            repo = tmp.path / "checkout"
            shutil.copytree(harness.SOURCE_DIR / "proto", repo / "proto")
            shutil.copytree(harness.SOURCE_DIR / "client" / "python", repo / "client" / "python",
                            ignore=shutil.ignore_patterns("build", "*.egg-info", "_gen",
                                                          "__pycache__", "tests"))
            venv = tmp.path / "venv"
            subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)],
                           check=True)
            env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PIP_INDEX_URL")}
            python = str(venv / "bin" / "python")
            pip = subprocess.run([python, "-m", "pip", "install", "--no-index",
                                  "--disable-pip-version-check", "./client/python"],
                                 cwd=repo, env=env, capture_output=True, text=True)
            self.assertEqual(pip.returncode, 0, pip.stdout + pip.stderr)
            check = subprocess.run(
                [python, "-c",
                 "import diffclone_client as d, diffclone_client._gen.diffclone.v1.policy_pb2 as p;"
                 "print(d.__file__); print(p.DESCRIPTOR.message_types_by_name['ActRequest']"
                 ".fields_by_name['prefix_actions'].number);"
                 "print(d.PolicyClient('127.0.0.1:1').target)"],
                cwd=tmp.path, env=env, capture_output=True, text=True)
            self.assertEqual(check.returncode, 0, check.stderr)
            lines = check.stdout.split()
            self.assertTrue(lines[0].startswith(str(venv)), lines)
            self.assertEqual(lines[1:], ["10", "127.0.0.1:1"])
        finally:
            tmp.cleanup()


if __name__ == "__main__":
    unittest.main()
