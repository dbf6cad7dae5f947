"""Behavior policies that make context data: calibrated optimal/uniform mixtures, experts."""
