"""How an actor is made and judged: TD3, SAC, evaluation, reports, robustness, sweeps.

Uses `policies` (the networks, the policy file) and the `sim_bridge` core (evaluation runs
through it, so what is measured offline is what runs on ROS).
"""
