"""Transformer backbone and heads."""
