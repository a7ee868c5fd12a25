"""Setting a policy node's `policy` parameter through the standard parameter service."""

from __future__ import annotations

import rclpy
from rclpy.parameter import Parameter

from sim_bridge.ros_process import ensure_local_discovery, init


def swap(policy: str, node_name: str = "policy_node", timeout: float = 10.0, argv: list[str] | None = None,
         ) -> tuple[bool, str]:
    """(accepted, reason) from the node's SetParametersResult; (False, why) if the node is not there.

    Bad ROS arguments in `argv` raise sim_bridge.ros_process.RosArgsError.
    """
    from rclpy.parameter_client import AsyncParameterClient

    ensure_local_discovery()
    context = rclpy.Context()
    init(argv or ["qmlp-swap"], context)
    try:
        node = rclpy.create_node("qmlp_swap", context=context, start_parameter_services=False)
        executor = rclpy.executors.SingleThreadedExecutor(context=context)
        try:
            client = AsyncParameterClient(node, node_name)
            if not client.wait_for_services(timeout_sec=timeout):
                return False, f"no node {node_name!r} answering parameter services within {timeout:g} s"
            future = client.set_parameters([Parameter("policy", Parameter.Type.STRING, policy)])
            executor.add_node(node)
            executor.spin_until_future_complete(future, timeout_sec=timeout)
            if not future.done():
                return False, f"{node_name} did not answer within {timeout:g} s"
            result = future.result().results[0]
            return bool(result.successful), (result.reason or policy)
        finally:
            executor.shutdown(timeout_sec=1.0)  # before the context goes: see launcher.Monitor.close
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
