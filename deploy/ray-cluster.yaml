# Ray cluster launcher config for hostpg on AWS: one CPU head node (Prefect server, MLflow
# server, Prefect worker, Ray head, the CPU stages of every flow) and autoscaled GPU worker
# nodes, one GPU each, that run the HOPG jobs (flows/hopg_jobs.py asks Ray for num_gpus=1 per
# job whenever the cluster has GPUs).
#
#   ray up deploy/ray-cluster.yaml        # from the repository root (file_mounts ship ".")
#   ray attach deploy/ray-cluster.yaml    # a shell on the head, environment already set
#   ray down deploy/ray-cluster.yaml
#
# Two values are specific to your AWS account and must be set before `ray up` (search "SITE"):
# the GPU machine image (ImageId) and the EFS file system that holds HOSTPG_HOME. Every node
# mounts it at /mnt/hostpg: stages exchange store paths, never arrays, so every node must see
# the same captures/ and assets/. Ray token authentication: `ray up` ships this machine's
# token ($RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token, created if missing) to every node.
cluster_name: hostpg

max_workers: 8               # GPU nodes at most: a 77-sequence batch runs 8 HOPG jobs at a time
upscaling_speed: 1.0
idle_timeout_minutes: 10     # GPU nodes go away 10 min after the last HOPG job

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false  # terminate idle GPU nodes instead of keeping them stopped

auth:
  ssh_user: ubuntu

available_node_types:
  head.cpu:
    # No GPU on the head: HOPG jobs (num_gpus=1) can only be placed on gpu workers.
    resources: {"CPU": 8, "GPU": 0}
    node_config:
      InstanceType: m6i.2xlarge          # 8 vCPU, 32 GB: HOST inference, PGO, ICP, export on CPU
      # SITE: an Ubuntu 24.04 (Python 3.12) NVIDIA-driver AMI for your region, e.g. the ID of
      # "Deep Learning Base OSS Nvidia Driver GPU AMI (Ubuntu 24.04)"; the same AMI on both types.
      ImageId: ami-0123456789abcdef0
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
  worker.gpu:
    min_workers: 0
    max_workers: 8
    resources: {"CPU": 4, "GPU": 1}
    node_config:
      InstanceType: g5.xlarge            # 1x A10G 24 GB, 4 vCPU, 16 GB
      ImageId: ami-0123456789abcdef0     # SITE: same AMI as the head
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}

head_node_type: head.cpu

# The repository (code and shipped HOST checkpoint), without local state, on every node.
file_mounts:
  "~/hostpg": "."
rsync_exclude:
  - ".git"
  - ".venv"
  - ".hostpg"
  - "mlruns"
  - "**/__pycache__"
  - "benchmarks/_work"

setup_commands:
  - sudo apt-get update -qq && sudo apt-get install -y -qq python3-venv make nfs-common >/dev/null
  # Shared data root (SITE: your EFS file system's DNS name). Same path on every node.
  - >-
    sudo mkdir -p /mnt/hostpg && (mountpoint -q /mnt/hostpg ||
    sudo mount -t nfs4 -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2
    fs-0123456789abcdef0.efs.us-west-2.amazonaws.com:/ /mnt/hostpg)
  # hostpg the way `make setup` installs it (system libraries, .venv, torch, hostpg), plus the
  # Ray version this repo is tested with and boto3 for the autoscaler.
  - cd ~/hostpg && make setup PYTHON=python3
  - ~/hostpg/.venv/bin/pip install -q "ray[default]==2.61.0" boto3
  # Every login shell (and so every `ray start`, Ray worker and the Prefect worker) sees the venv
  # and the shared data root.
  - >-
    grep -q hostpg-env ~/.bashrc || printf '%s\n' '# hostpg-env'
    'export PATH=$HOME/hostpg/.venv/bin:$PATH HOSTPG_HOME=/mnt/hostpg HOSTPG_REPO=$HOME/hostpg'
    'export HOSTPG_RAY_ADDRESS=127.0.0.1:6379 RAY_USAGE_STATS_ENABLED=0' >> ~/.bashrc

head_setup_commands:
  # Prefect and MLflow servers on the head's loopback (SSH-tunnel to see their UIs); their
  # SQLite files on the head's local disk (SQLite must not live on NFS), not on /mnt/hostpg.
  - >-
    grep -q hostpg-head-env ~/.bashrc || printf '%s\n' '# hostpg-head-env'
    'export HOSTPG_PREFECT_API_URL=http://127.0.0.1:4200/api PREFECT_API_URL=http://127.0.0.1:4200/api'
    'export HOSTPG_MLFLOW_TRACKING_URI=http://127.0.0.1:5000' >> ~/.bashrc

worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml --num-gpus=0 --dashboard-host=127.0.0.1
  # Idempotent: a restart by `ray up` finds them running and leaves them.
  - HOSTPG_HOME=$HOME/hostpg-services HOSTPG_SERVICES="prefect mlflow" ~/hostpg/deploy/services.sh up >/dev/null

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
