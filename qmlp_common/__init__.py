"""Small helpers every package may use: no ROS, no torch, no environment, only the standard library.

- `qmlp_common.atomic`: atomic file writes (policy files, checkpoints, replay-log segments, progress.csv).
- `qmlp_common.field_docs`: the docstrings under dataclass fields, the manual of every config.

It imports none of `policies`, `sim_bridge`, `training`, `qmlp_ros`; all of them may import it.
"""
