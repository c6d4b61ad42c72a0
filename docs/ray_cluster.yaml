# A Ray cluster of machines you can reach by SSH, for training.sweep (docs/cluster.md).
#   .venv/bin/ray up docs/ray_cluster.yaml    # needs ray[default] of the same version on this machine
# Replace the hosts, the user, the key, REPOSITORY_URL and /shared. Every node gets this repository
# at ~/fastadapt_ros with its venv, and must mount the shared file system at /shared, where the
# sweep directories go (workers write the runs, the driver reads them).
cluster_name: fastadapt-sweeps
provider:
  type: local
  head_ip: head.example.org
  worker_ips: [worker-1.example.org, worker-2.example.org]
auth:
  ssh_user: researcher
  ssh_private_key: ~/.ssh/id_ed25519
# On-premises nodes are all there from the start: as many workers as worker_ips.
min_workers: 2
max_workers: 2
setup_commands:
  - test -d ~/fastadapt_ros || git clone REPOSITORY_URL ~/fastadapt_ros
  - cd ~/fastadapt_ros && git pull --ff-only && bash scripts/setup_env.sh
  - mountpoint -q /shared  # the shared file system for SWEEP_DIR must be there
# Ray is started from the repository with it on the import path, so that its workers import
# training.sweep; the venv's ray is the version the sweep was written against.
head_start_ray_commands:
  - cd ~/fastadapt_ros && .venv/bin/ray stop
  - >-
    cd ~/fastadapt_ros && PYTHONPATH=$PWD .venv/bin/ray start --head --port=6379
    --disable-usage-stats --include-dashboard=false --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - cd ~/fastadapt_ros && .venv/bin/ray stop
  - cd ~/fastadapt_ros && PYTHONPATH=$PWD .venv/bin/ray start --address=$RAY_HEAD_IP:6379 --disable-usage-stats
