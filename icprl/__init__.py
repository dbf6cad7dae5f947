"""icprl: in-context reinforcement learning from preferences alone (ICPRL), on Ray.

Importing it registers the Gymnasium environment ``icprl/DarkRoom-v0`` (the one side effect an import
has here, as Gymnasium's convention asks: cheap, and idempotent): ``gymnasium.make("icprl/DarkRoom-v0",
goal=(x, y))`` works after ``import icprl``.
"""

import gymnasium as _gym

__version__ = "0.1.0"

if "icprl/DarkRoom-v0" not in _gym.registry:
    _gym.register(id="icprl/DarkRoom-v0", entry_point="icprl.tasks.darkroom:DarkRoomEnv")
