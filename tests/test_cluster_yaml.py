"""cluster.yaml must satisfy the cluster launcher's schema that ships inside the ray package."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import ray
import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_cluster_yaml_matches_ray_schema():
    schema = json.loads((Path(ray.__file__).parent / "autoscaler" / "ray-schema.json").read_text())
    config = yaml.safe_load((ROOT / "cluster.yaml").read_text())
    jsonschema.validate(config, schema)
    nodes = config["available_node_types"]
    assert "GPU" not in nodes[config["head_node_type"]]["resources"]
    gpu = [n for n in nodes.values() if n["resources"].get("GPU")]
    assert gpu and all(n["min_workers"] == 0 for n in gpu)
    assert any("pip install -e ~/icprl" in c for c in config["setup_commands"])


def test_mlflow_server_is_private_and_keeps_its_artifacts_in_the_bucket():
    """The head's MLflow server answers on loopback only (reached through `ray dashboard`'s SSH
    forward), keeps artifacts in the bucket and its database where the README's backup reads it."""
    config = yaml.safe_load((ROOT / "cluster.yaml").read_text())
    (server,) = [c for c in config["head_start_ray_commands"] if "mlflow server" in c]
    assert "--host 127.0.0.1" in server and "0.0.0.0" not in server
    assert "--artifacts-destination s3://YOUR_BUCKET/" in server
    assert "--backend-store-uri sqlite:///$HOME/mlflow/mlflow.db" in server
    readme = (ROOT / "README.md").read_text()
    for command in (
        "ray dashboard cluster.yaml --port 5000 --remote-port 5000",
        "ray job submit --address http://127.0.0.1:8265 --working-dir . -- python jobs/full_sweep.py",
        "--tracking-uri http://127.0.0.1:5000",
        "~/mlflow/mlflow.db",
    ):
        assert command in readme, command
