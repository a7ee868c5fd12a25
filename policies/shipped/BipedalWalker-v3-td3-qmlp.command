./qmlp train --env BipedalWalker-v3 --algo td3 --actor qmlp --steps 300000 --seeds 0-4 --preset paper --out runs/repro   # seed 0
