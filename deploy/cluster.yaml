# Ray cluster launcher: one head and CPU worker nodes running aec_dist.
#   ray up deploy/cluster.yaml
#   ray submit / ray job submit ... -- python -m aec_dist.launch --workers 12
# `ray up` ships this machine's Ray token (~/.ray/auth_token, made with
# `ray get-auth-token --generate` if missing) to every node, so token auth stays on.
cluster_name: aec-dist

max_workers: 4
idle_timeout_minutes: 10

provider:
  type: aws
  region: eu-central-1
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    # The head runs the launcher, the parameter server and the evaluator (0 CPUs each)
    # plus simulator workers on its own CPUs.
    resources: {}
    node_config:
      InstanceType: c7i.4xlarge
      ImageId: ami-0faab6bdbac9486fb  # Ubuntu 22.04 LTS; any image with Python 3.11 works
  cpu_worker:
    min_workers: 1
    max_workers: 4
    resources: {}
    node_config:
      InstanceType: c7i.4xlarge
      ImageId: ami-0faab6bdbac9486fb

head_node_type: head

# The checkout is copied to every node and installed there.
file_mounts:
  ~/aec_dist: .

setup_commands:
  - sudo apt-get update -y && sudo apt-get install -y python3.11 python3.11-venv
  - test -d ~/venv || python3.11 -m venv ~/venv
  - ~/venv/bin/pip install "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
  - ~/venv/bin/pip install -e ~/aec_dist
  - grep -q "source ~/venv/bin/activate" ~/.bashrc || echo "source ~/venv/bin/activate" >> ~/.bashrc

head_start_ray_commands:
  - ray stop
  # --dashboard-host 0.0.0.0: the dashboard (jobs API, metrics) is reached through the
  # token; keep its port firewalled to your network anyway.
  - ray start --head --port=6379 --dashboard-host=0.0.0.0 --metrics-export-port=8080 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379 --metrics-export-port=8080
