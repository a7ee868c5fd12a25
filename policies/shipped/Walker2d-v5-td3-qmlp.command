./qmlp train --env Walker2d-v5 --algo td3 --actor qmlp --steps 300000 --seeds 0-2 --preset paper --out "runs/Walker2d-v5-td3-qmlp-s{seed}"   # seed 0
