"""The simulated robot: a plain-Python core (env, stepping, perturbations) and, around it,
the ROS 2 bridge node. Evaluation in `training` runs through the same core.

Two modules import ROS: `sim_bridge.node` (the bridge node) and `sim_bridge.ros_process`
(the process plumbing every node of the project shares: environment, signals, parent watch,
`run_node()`, `Pump`). `sim_bridge.topics` is the topic contract as plain data; only its
`qos()` imports rclpy, when called. Every other module (`core`, `envs`, `joints`, `noise`,
`params`, `perturb`, `stepper`, ...) imports no ROS: the import contract in pyproject.toml
(`lint-imports`, run by ./run-tests) keeps it so.
"""
