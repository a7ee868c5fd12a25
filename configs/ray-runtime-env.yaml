# Ray runtime_env for a cluster whose workers do not have qmlp-ros installed:
#   qmlp sweep configs/paper-full.yaml --backend ray --address HEAD:6379 --storage s3://bucket/sweep \
#       --runtime-env configs/ray-runtime-env.yaml
# Run it from the checkout's root: the driver uploads the checkout (working_dir; what .gitignore names and
# the excludes below stay behind) and every node installs the training dependencies once, into a virtualenv
# that Ray keeps for this runtime_env (pip). The versions are pyproject.toml's (a test keeps them so). On a
# cluster where every node has `pip install 'qmlp-ros[ray]'`, no runtime_env is needed.
working_dir: .
excludes: [".git", "results", "bags", "tests"]
pip:
  - torch==2.13.0
  - mujoco==4.1.0
  - gymnasium[mujoco,box2d]==1.4.0
  - safetensors>=0.4
  - numpy>=1.26
  - pyyaml>=6
  - tqdm>=4.66
  - tensorboard>=2.15
  - pyarrow>=14
