"""What the Python client's tests share: the build's programs on loopback, fixtures, certificates.

The ctests (tests/CMakeLists.txt, label `python`) set PYTHONPATH to the staged package
(gen_stubs.py --stage BUILD/python) and DIFFCLONE_BUILD_DIR / DIFFCLONE_TESTDATA; by hand:
    /usr/bin/python3 client/python/gen_stubs.py --stage build/python
    cd client/python/tests && PYTHONPATH=../../../build/python /usr/bin/python3 -m unittest -v
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import List, Optional

SOURCE_DIR = Path(os.environ.get("DIFFCLONE_SOURCE_DIR",
                                 Path(__file__).resolve().parents[3]))
BUILD_DIR = Path(os.environ.get("DIFFCLONE_BUILD_DIR", SOURCE_DIR / "build"))
TESTDATA = Path(os.environ.get("DIFFCLONE_TESTDATA", BUILD_DIR / "testdata"))
TINY_MODEL = TESTDATA / "tiny" / "model.bin"
SCOOP_MODEL = TESTDATA / "tiny" / "model_scoop.bin"
BC_MODEL = TESTDATA / "tiny" / "model_bc.bin"
POUR_MODEL = SOURCE_DIR / "models" / "pour.bin"
PHOTO = SOURCE_DIR / "tests" / "data" / "photos" / "rocket.jpg"
JOINTS = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]


def binary(relative: str) -> str:
    path = BUILD_DIR / relative
    if not os.access(path, os.X_OK):
        raise FileNotFoundError(f"{path} is not built (DIFFCLONE_BUILD_DIR={BUILD_DIR})")
    return str(path)


class Process:
    """A program of the build started on a free loopback port (it prints the port it got)."""

    def __init__(self, argv: List[str], port_pattern: str, name: str) -> None:
        self.name = name
        self.log = tempfile.NamedTemporaryFile(prefix=f"{name}_", suffix=".log", delete=False)
        self.proc = subprocess.Popen(argv, stdout=self.log, stderr=subprocess.STDOUT)
        self.port = self._wait_port(port_pattern)
        self.target = f"127.0.0.1:{self.port}"

    def output(self) -> str:
        with open(self.log.name, errors="replace") as f:
            return f.read()

    def _wait_port(self, pattern: str, timeout: float = 60.0) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.output())
            if m:
                return int(m.group(1))
            if self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited {self.proc.returncode}:\n{self.output()}")
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"{self.name} never said its port:\n{self.output()}")

    def wait(self, timeout: float = 30.0) -> int:
        return self.proc.wait(timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        os.unlink(self.log.name)


def start_server(*weights: Path, extra: Optional[List[str]] = None) -> Process:
    """diffclone_server on 127.0.0.1, a free port, no metrics port; .target is host:port."""
    argv = [binary("server/diffclone_server"), "--weights", ",".join(map(str, weights or
            [TINY_MODEL])), "--host", "127.0.0.1", "--port", "0", "--metrics_port", "-1",
            "--max_batch_size", "4", *(extra or [])]
    return Process(argv, r" on 127\.0\.0\.1:(\d+)", "diffclone_server")


def start_bridge(horizon: int = 300, episodes: int = 1, realtime: bool = False) -> Process:
    """diffclone_sim bridge (the simulated Panda's RobotBridge) on a free loopback port."""
    argv = [binary("sim_client/diffclone_sim"), "bridge", "--listen", "127.0.0.1:0",
            "--episodes", str(episodes), "--horizon", str(horizon)]
    if realtime:
        argv.append("--realtime")
    return Process(argv, r"listening on port (\d+)", "diffclone_sim_bridge")


OPENSSL_CNF = """[req]
distinguished_name = dn
[dn]
[ca]
basicConstraints = critical, CA:TRUE
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
[server]
basicConstraints = CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth
subjectAltName = DNS:localhost, IP:127.0.0.1
authorityKeyIdentifier = keyid
[client]
basicConstraints = CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = clientAuth
authorityKeyIdentifier = keyid
"""


def make_pki(directory: Path) -> None:
    """ca.pem, server.{pem,key} (localhost, 127.0.0.1) and client.{pem,key}, as tests/tls_test.cc
    makes them with the openssl command line."""
    (directory / "openssl.cnf").write_text(OPENSSL_CNF)
    newkey = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=directory, check=True, capture_output=True)
    run("req", "-x509", *newkey, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj",
        "/CN=diffclone-test-ca", "-config", "openssl.cnf", "-extensions", "ca")
    for serial, (name, cn) in enumerate([("server", "localhost"), ("client", "robot-1")], 2):
        run("req", "-new", *newkey, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj",
            f"/CN={cn}", "-config", "openssl.cnf")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-set_serial", str(serial), "-days", "2", "-out", f"{name}.pem", "-extfile",
            "openssl.cnf", "-extensions", name)


class TempDir:
    """A temporary folder removed at cleanup()."""

    def __init__(self) -> None:
        self.path = Path(tempfile.mkdtemp(prefix="diffclone_py_"))

    def cleanup(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
