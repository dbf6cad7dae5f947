"""Baselines: Double Thompson Sampling for dueling bandits."""
