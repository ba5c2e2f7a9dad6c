"""The generated gRPC stubs (diffclone_client._gen), with a clear error when they are missing.

They exist in an installed package (setup.py generates them) and in a staged build tree
(gen_stubs.py --stage DIR); a bare source checkout has none.
"""
try:
    from ._gen.diffclone.v1 import policy_pb2, policy_pb2_grpc  # noqa: F401
    from ._gen.diffclone.v1 import robot_bridge_pb2, robot_bridge_pb2_grpc  # noqa: F401
except ImportError as e:  # pragma: no cover - depends on how the package was set up
    raise ImportError(
        "diffclone_client: the generated stubs (diffclone_client._gen) are missing. Install the "
        "package (pip install ./client/python) or stage it: /usr/bin/python3 "
        "client/python/gen_stubs.py --stage DIR and put DIR on PYTHONPATH") from e
