./qmlp train --env HalfCheetah-v5 --algo td3 --actor mlp --steps 300000 --seed 0 --preset paper --out runs/HalfCheetah-v5-td3-mlp-s0
