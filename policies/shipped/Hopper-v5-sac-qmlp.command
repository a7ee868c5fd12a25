./qmlp train --env Hopper-v5 --algo sac --actor qmlp --steps 300000 --seeds 0-2 --preset paper --out "runs/Hopper-v5-sac-qmlp-s{seed}"   # seed 0
