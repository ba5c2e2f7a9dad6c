"""pip install ./client/python: the diffclone_client package, stubs generated at build time.

No pyproject.toml on purpose: with setuptools and wheel present (Debian: python3-setuptools,
python3-wheel) pip then builds in place without an isolated build environment, so nothing is
fetched. The dependencies are Debian's python3-grpcio, python3-protobuf and python3-numpy;
pip sees them installed (a venv needs --system-site-packages) and fetches nothing.
"""
import os
import sys

from setuptools import setup
from setuptools.command.build_py import build_py

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gen_stubs  # noqa: E402  (the file beside this one)


class BuildWithStubs(build_py):
    """build_py that first runs protoc on the repository's proto/ into the build folder."""

    def run(self):
        super().run()
        if not self.dry_run:
            from pathlib import Path
            gen_stubs.generate(Path(self.build_lib))


setup(
    name="diffclone_client",
    version="0.1.0",
    description="Python client of the DiffClone policy server (diffclone.v1.Policy)",
    packages=["diffclone_client"],
    python_requires=">=3.9",
    install_requires=["grpcio>=1.51", "protobuf>=3.21", "numpy>=1.21"],
    cmdclass={"build_py": BuildWithStubs},
)
