"""Tracking: MLflow behind :class:`.mlflow_store.Tracker`; :func:`.log.log_report` logs any study's
report, :func:`.log.open_sweep` / :func:`.log.close_sweep` the sweep's own run."""
