./qmlp train --env BipedalWalker-v3 --algo td3 --actor mlp --steps 300000 --seeds 0-4 --preset paper --out runs/repro   # seed 2
