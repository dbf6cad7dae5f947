# Ray cluster launcher config for icprl: a CPU head (Ray head, MLflow server, the job driver) and GPU
# workers that scale from zero. `ray up cluster.yaml`, then from the repo root:
#   ray job submit --address http://<head>:8265 --working-dir . -- python jobs/full_sweep.py --preset paper \
#       --tracking-uri http://<head>:5000 --storage s3://<bucket>/icprl_store
# Every node reads and writes <bucket> (datasets, experts, checkpoints): give the nodes an IAM instance
# profile that allows it (node_config: IamInstanceProfile), or use a path every node mounts (EFS).
# Validated against the schema inside the ray package by tests/test_cluster_yaml.py.
cluster_name: icprl
max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: true

auth:
  ssh_user: ubuntu

available_node_types:
  head.cpu:
    # The head runs the job driver, Ray Data generation and evaluation tasks; no GPU.
    resources: {"CPU": 8}
    node_config:
      InstanceType: m5.2xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200
  worker.gpu:
    # One Ray Train worker per GPU; scales from zero when a sweep asks for GPUs.
    min_workers: 0
    max_workers: 8
    resources: {"CPU": 4, "GPU": 1}
    node_config:
      InstanceType: g5.xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200

head_node_type: head.cpu

file_mounts:
  "~/icprl": "."

setup_commands:
  - python -m pip install --upgrade pip
  - python -m pip install torch
  - python -m pip install -e ~/icprl

head_setup_commands: []
worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml
  - nohup mlflow server --backend-store-uri sqlite:///$HOME/mlflow.db --artifacts-destination $HOME/mlartifacts --host 0.0.0.0 --port 5000 > ~/mlflow.log 2>&1 &

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379
