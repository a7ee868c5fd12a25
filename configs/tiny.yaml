# A sweep small enough for tests: 1 env x 1 algo x 2 actors x 1 seed x 400 steps on Pendulum-v1.
# Pendulum has no paper preset, so the actor settings are given under train.
out: runs/tiny
envs: [Pendulum-v1]
algos: [td3]
actors: [mlp, qmlp]
seeds: [0]
steps: 400
preset: null
train:
  hidden: 32
  start_steps: 200
  batch_size: 32
  eval_every: 200
  eval_episodes: 1
  checkpoint_every: 200
