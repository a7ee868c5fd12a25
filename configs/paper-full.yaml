# The paper's full protocol (Tables I-II, Figure 3): 6 envs x 2 algos x 2 actors x 5 seeds x 1M steps
# = 120 runs, 120M environment steps. Every run is `qmlp train --preset paper` (Table V actor settings,
# the paper's TD3/SAC hyperparameters, evaluation every 5,000 steps with 10 episodes).
#   qmlp sweep configs/paper-full.yaml --dry-run                       # the plan
#   qmlp sweep configs/paper-full.yaml --jobs 16                       # one machine
#   qmlp sweep configs/paper-full.yaml --backend ray --address auto    # a Ray cluster (out on shared storage)
#   qmlp report runs/paper-full --out reports/paper-full
#   qmlp robustness runs/paper-full --out reports/paper-full-noise
out: runs/paper-full
envs: [Ant-v5, HalfCheetah-v5, Hopper-v5, Humanoid-v5, Walker2d-v5, BipedalWalker-v3]
algos: [td3, sac]
actors: [mlp, qmlp]
seeds: [0, 1, 2, 3, 4]
steps: 1000000
preset: paper
train:
  eval_every: 5000
  eval_episodes: 10
