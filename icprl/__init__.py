"""icprl: in-context reinforcement learning from preferences alone (ICPRL), on Ray."""

__version__ = "0.1.0"
