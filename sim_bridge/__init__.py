"""The simulated robot: a plain-Python core (env, stepping, perturbations) and, around it,
the ROS 2 bridge node. Evaluation in `training` runs through the same core.

`sim_bridge.core`, `sim_bridge.envs` and `sim_bridge.noise` import no ROS; only
`sim_bridge.node` does.
"""
