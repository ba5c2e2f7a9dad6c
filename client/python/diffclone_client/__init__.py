"""diffclone_client: the Python client of the DiffClone policy server (diffclone.v1.Policy).

    from diffclone_client import PolicyClient
    client = PolicyClient("localhost:50051")
    result = client.act(image, joints, seed=7)   # result.actions: (horizon, action_dim) float32

- PolicyClient: health, info, models, act, control (client.py, control.py).
- ChunkExecutor: chunks to one target per tick, calls in the background (executor.py).
- LeRobotPolicy: reset() / select_action(observation) for LeRobot-style loops (lerobot.py).
- RobotBridge, RateLoop, JointLimiter: the robot side of a loop (bridge.py, loop.py).
- PolicyError: every failure, with the gRPC status code and the server's message.
See client/python/README.md and docs/api.md.
"""
from .bridge import RobotBridge, RobotState, TargetSession
from .channel import TlsOptions, read_token_file
from .client import PolicyClient
from .control import ControlStream
from .errors import PolicyError
from .executor import ChunkExecutor, Prefix, TickTarget, resolve_continuation
from .lerobot import LeRobotPolicy
from .loop import JointLimiter, RateLoop
from .results import ActResult, Chunk, Timings

__all__ = ["ActResult", "Chunk", "ChunkExecutor", "ControlStream", "JointLimiter",
           "LeRobotPolicy", "PolicyClient", "PolicyError", "Prefix", "RateLoop", "RobotBridge",
           "RobotState", "TargetSession", "TickTarget", "Timings", "TlsOptions",
           "read_token_file", "resolve_continuation"]
__version__ = "0.1.0"
