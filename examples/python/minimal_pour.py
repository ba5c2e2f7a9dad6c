"""The pour in thirteen lines of user code (client/python/README.md): the server on :50051, the
simulated Panda's bridge on :50061 (DIFFCLONE_SERVER and DIFFCLONE_BRIDGE override them)."""
import os
from diffclone_client import ChunkExecutor, PolicyClient, RobotBridge

policy = PolicyClient(os.environ.get("DIFFCLONE_SERVER", "localhost:50051"))
bridge = RobotBridge(os.environ.get("DIFFCLONE_BRIDGE", "localhost:50061"))
executor = ChunkExecutor(policy, tick_period=0.01)
target = bridge.state().joints
with bridge.session() as session:
    for tick, state in session.ticks(100, with_image=executor.wants_observation):
        if state.image is not None:
            executor.submit(tick, state.image, state.joints)
        t = executor.tick(tick).target  # None: no chunk in time, hold the last target
        target = target if t is None else t
        session.send(target, tick)
print(session.summary.reason)
