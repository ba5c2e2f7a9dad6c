#!/usr/bin/env python3
"""Generates the package's gRPC stubs from the repository's proto/ files (stdlib only).

The stubs are never committed nor edited by hand: they are made from proto/diffclone/v1/*.proto
by protoc and the gRPC Python plugin (Debian: protobuf-compiler, protobuf-compiler-grpc) into
the subpackage diffclone_client._gen. The protos are mapped under that package's path
(`--proto_path=diffclone_client/_gen=PROTO_DIR`), so the generated modules import each other
as `diffclone_client._gen.diffclone.v1...` and nothing is added at the top level of sys.path.

  gen_stubs.py --out DIR            writes DIR/diffclone_client/_gen/... (setup.py's build step)
  gen_stubs.py --stage DIR          copies the package's sources to DIR/diffclone_client and
                                    generates the stubs there: PYTHONPATH=DIR uses it from a
                                    build tree without installing (the ctests do this)
Environment: PROTOC (default protoc), GRPC_PYTHON_PLUGIN (default /usr/bin/grpc_python_plugin).
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
PACKAGE = "diffclone_client"
GEN = f"{PACKAGE}/_gen"
# The protos the client uses, relative to proto/. (grpc/health is not generated: the client
# speaks the two-field health messages itself, so it cannot clash with grpcio-health-checking.)
PROTOS = ["diffclone/v1/policy.proto", "diffclone/v1/robot_bridge.proto"]


def default_proto_dir() -> Path:
    """proto/ of the repository this file sits in (client/python/../../proto), or
    $DIFFCLONE_PROTO_DIR."""
    return Path(os.environ.get("DIFFCLONE_PROTO_DIR", HERE.parent.parent / "proto"))


def generate(out: Path, proto_dir: Path | None = None) -> list[Path]:
    """Runs protoc into out/diffclone_client/_gen; returns the files written."""
    proto_dir = (proto_dir or default_proto_dir()).resolve()
    missing = [p for p in PROTOS if not (proto_dir / p).is_file()]
    if missing:
        raise SystemExit(f"gen_stubs: {proto_dir} has no {', '.join(missing)} (set "
                         "DIFFCLONE_PROTO_DIR to the repository's proto/ folder)")
    protoc = os.environ.get("PROTOC", "protoc")
    plugin = os.environ.get("GRPC_PYTHON_PLUGIN", "/usr/bin/grpc_python_plugin")
    if shutil.which(protoc) is None or not os.access(plugin, os.X_OK):
        raise SystemExit(f"gen_stubs: needs {protoc} and {plugin} (Debian: apt-get install "
                         "protobuf-compiler protobuf-compiler-grpc; scripts/install_deps.sh)")
    gen = out / GEN
    if gen.exists():
        shutil.rmtree(gen)
    gen.mkdir(parents=True)
    subprocess.run([protoc, f"--proto_path={GEN}={proto_dir}", f"--python_out={out}",
                    f"--grpc_out={out}", f"--plugin=protoc-gen-grpc={plugin}",
                    *[f"{GEN}/{p}" for p in PROTOS]], check=True)
    # Regular packages (setuptools packs only those), each with an empty __init__.py.
    for d in [gen, *[p for p in gen.rglob("*") if p.is_dir()]]:
        (d / "__init__.py").touch()
    return sorted(p for p in gen.rglob("*.py"))


def stage(out: Path, proto_dir: Path | None = None) -> None:
    """Copies the package's sources to out/diffclone_client and generates the stubs in it."""
    dest = out / PACKAGE
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(HERE / PACKAGE, dest,
                    ignore=shutil.ignore_patterns("_gen", "__pycache__", "*.pyc"))
    generate(out, proto_dir)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--out", type=Path, help="write DIR/diffclone_client/_gen")
    group.add_argument("--stage", type=Path, help="copy the package to DIR and generate there")
    parser.add_argument("--proto_dir", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.stage is not None:
        stage(args.stage, args.proto_dir)
    else:
        generate(args.out, args.proto_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
