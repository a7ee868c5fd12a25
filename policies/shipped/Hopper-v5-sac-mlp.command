./qmlp train --env Hopper-v5 --algo sac --actor mlp --steps 300000 --seed 0 --preset paper --out runs/Hopper-v5-sac-mlp-s0
