"""Environments. Importing this package registers ``icprl/DarkRoom-v0`` with Gymnasium (cheap, idempotent)."""

import gymnasium as gym

if "icprl/DarkRoom-v0" not in gym.registry:
    gym.register(id="icprl/DarkRoom-v0", entry_point="icprl.envs.darkroom:DarkRoomEnv")
