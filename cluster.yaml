# Ray cluster launcher config for icprl: a CPU head (Ray head, MLflow server, the job driver) and GPU
# workers that scale from zero. Before `ray up cluster.yaml`, replace YOUR_BUCKET below (MLflow's
# artifacts) and give the nodes an IAM instance profile that may read and write it (node_config:
# IamInstanceProfile); then, from the repo root on your laptop (README, "On a Ray cluster"):
#   ray dashboard cluster.yaml &                                  # the job server on 127.0.0.1:8265
#   ray dashboard cluster.yaml --port 5000 --remote-port 5000 &   # the head's MLflow server on 127.0.0.1:5000
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- python jobs/full_sweep.py --preset paper \
#       --tracking-uri http://127.0.0.1:5000 --storage s3://YOUR_BUCKET/icprl_store
# The MLflow server listens on the head's loopback only (no authentication: reach it through the SSH
# forward above); its artifacts go to the bucket, its run database to ~/mlflow/mlflow.db on the head's
# volume, which `ray down` keeps (cache_stopped_nodes) until the instance is terminated: back it up
# with the README's `ray exec ... sqlite3 backup` command before terminating.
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
      IamInstanceProfile:
        Name: icprl-bucket-access   # an instance profile that may read and write YOUR_BUCKET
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
      IamInstanceProfile:
        Name: icprl-bucket-access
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
  # ray job stop sends the driver SIGTERM (it closes its MLflow run as KILLED) and SIGKILL after this many s
  - ulimit -n 65536; RAY_JOB_STOP_WAIT_TIME_S=30 ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml
  - mkdir -p ~/mlflow && nohup mlflow server --host 127.0.0.1 --port 5000 --backend-store-uri sqlite:///$HOME/mlflow/mlflow.db --artifacts-destination s3://YOUR_BUCKET/icprl/mlflow-artifacts > ~/mlflow/server.log 2>&1 &

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379
