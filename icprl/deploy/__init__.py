"""Deployment on held-out tasks: offline (a fixed context) per environment, batched and KV-cached."""
