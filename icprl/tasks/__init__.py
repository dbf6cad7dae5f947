"""Environments (``icprl/DarkRoom-v0`` is registered with Gymnasium by ``import icprl``)."""
