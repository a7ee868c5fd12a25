# The paper's ablation study (section "Ablation Study", the figure of Ant, HalfCheetah and Hopper): the
# Q-MLP beside the L-MLP (a linear branch, the "structured control net") and the LQ-MLP (both branches),
# TD3 only, 5 seeds x 1M steps; "for all experiments we choose n_h = 64 and kappa = 1.0", whatever the env
# (`--preset ablation`; not Table V). The MLP (n_h = 256, as in the main study) is the baseline that
# `qmlp report` compares every actor with: its runs are the main study's MLP runs (same settings).
# 3 envs x 1 algo x 4 actors x 5 seeds = 60 runs, 60M environment steps. kappa = 1.0 on Ant-v5 (N = 105) is
# n_f = 5,565: A and B hold 1.17M weights, so its Q-MLP and LQ-MLP runs are the slow ones.
#   ./qmlp sweep configs/ablation.yaml --dry-run      # the plan
#   ./qmlp sweep configs/ablation.yaml --jobs 16      # one machine
#   ./qmlp report runs/ablation --out reports/ablation
out: runs/ablation
envs: [Ant-v5, HalfCheetah-v5, Hopper-v5]
algos: [td3]
actors: [mlp, qmlp, lmlp, lqmlp]
seeds: [0, 1, 2, 3, 4]
steps: 1000000
preset: ablation
train:
  eval_every: 5000
  eval_episodes: 10
