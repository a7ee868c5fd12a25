./qmlp train --env HalfCheetah-v5 --algo td3 --actor qmlp --steps 300000 --seed 0 --preset paper --out runs/HalfCheetah-v5-td3-qmlp-s0
