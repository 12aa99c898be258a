"""rtrl's environments for Python, as Gymnasium envs.

    import rtrl
    env = rtrl.make("sim-classic-lidar")        # the synthetic world, 19-beam lidar
    env = rtrl.make("sim-oval-images", sim={"action_delay": 2})
    env = rtrl.make("sim-oval-lidar", delays={"action": {"law": "wifi"}})
    env = rtrl.make("pendulum")
    env = rtrl.make("live-sim")                 # the `rtrl sim` window, in real time

Every id is also registered with Gymnasium as ``rtrl/ID-v0`` (``gymnasium.make``). Keyword
arguments are sections of rtrl's config (docs/config.md), and ``config=`` reads an rtrl config
file; see docs/python.md.
"""

from ._rtrl import BUILT_IN_TRACKS, EnvError
from .envs import LiveEnv, RtrlEnv, ids, make

__all__ = ["BUILT_IN_TRACKS", "EnvError", "LiveEnv", "RtrlEnv", "ids", "make"]


def _register():
    import gymnasium

    for env_id in ids():
        gymnasium.register(
            id=f"rtrl/{env_id}-v0",
            entry_point="rtrl.envs:make",
            kwargs={"env_id": env_id},
            disable_env_checker=False,
        )


_register()
