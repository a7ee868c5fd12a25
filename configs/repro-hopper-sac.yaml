# REPRODUCTION.md's Hopper-v5 SAC row at this machine's budget: Q-MLP and MLP actors (paper preset),
# 3 seeds x 300k env steps each, the paper's hyperparameters and evaluation protocol.
#   ./qmlp sweep configs/repro-hopper-sac.yaml --dry-run      # the plan
#   ./qmlp sweep configs/repro-hopper-sac.yaml --jobs 2       # two runs at a time (a run alone: ~370-430 TD3, ~260 SAC steps/s + evaluations)
#   .venv/bin/python scripts/reproduction.py --collect runs/repro   # copy results in, regenerate REPRODUCTION.md
# The runs behind REPRODUCTION.md were made as `qmlp train` runs with the same settings (seed 0 alone,
# seeds 1-2 seed-batched with --seeds 1-2: the same distribution per seed, not bit-identical).
out: runs/repro
envs: [Hopper-v5]
algos: [sac]
actors: [mlp, qmlp]
seeds: [0, 1, 2]
steps: 300000
preset: paper
train:
  eval_every: 5000
  eval_episodes: 10
