"""Setting a policy node's `policy` parameter through the standard parameter service.

    ok, reason = swap("policies/b.safetensors")          # what `qmlp swap` does: connect, set, close

    with SwapClient("policy_node") as client:             # swap at a moment of your choosing:
        client.connect(timeout=10)                        # discovery, the slow part (~1 s), first
        ...                                               # e.g. wait for an episode to end
        ok, reason = client.set("policies/b.safetensors") # then one service round trip
"""

from __future__ import annotations

import rclpy
from rclpy.parameter import Parameter

from sim_bridge.ros_process import ensure_local_discovery, init


class SwapClient:
    """A connection to one policy node's parameter services, in its own rclpy context.

    Bad ROS arguments in `argv` raise sim_bridge.ros_process.RosArgsError (at construction)."""

    def __init__(self, node_name: str = "policy_node", argv: list[str] | None = None) -> None:
        from rclpy.parameter_client import AsyncParameterClient

        ensure_local_discovery()
        self.node_name = node_name
        self._context = rclpy.Context()
        init(argv or ["qmlp-swap"], self._context)
        try:
            self._node = rclpy.create_node("qmlp_swap", context=self._context, start_parameter_services=False)
            self._executor = rclpy.executors.SingleThreadedExecutor(context=self._context)
            self._executor.add_node(self._node)
            self._client = AsyncParameterClient(self._node, node_name)
        except BaseException:
            rclpy.shutdown(context=self._context)
            raise

    def connect(self, timeout: float = 10.0) -> str | None:
        """Wait up to `timeout` s for the node's parameter services; None when they answer, else why not."""
        if not self._client.wait_for_services(timeout_sec=timeout):
            return f"no node {self.node_name!r} answering parameter services within {timeout:g} s"
        return None

    def set(self, policy: str, timeout: float = 10.0) -> tuple[bool, str]:
        """(accepted, reason) from the node's SetParametersResult; (False, why) if it did not answer."""
        future = self._client.set_parameters([Parameter("policy", Parameter.Type.STRING, policy)])
        self._executor.spin_until_future_complete(future, timeout_sec=timeout)
        if not future.done():
            return False, f"{self.node_name} did not answer within {timeout:g} s"
        result = future.result().results[0]
        return bool(result.successful), (result.reason or policy)

    def close(self) -> None:
        try:
            self._executor.shutdown(timeout_sec=1.0)  # before the context goes: see launcher.Monitor.close
            self._node.destroy_node()
        finally:
            rclpy.shutdown(context=self._context)

    def __enter__(self) -> SwapClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def swap(policy: str, node_name: str = "policy_node", timeout: float = 10.0, argv: list[str] | None = None,
         ) -> tuple[bool, str]:
    """(accepted, reason) from the node's SetParametersResult; (False, why) if the node is not there.

    Bad ROS arguments in `argv` raise sim_bridge.ros_process.RosArgsError.
    """
    with SwapClient(node_name, argv) as client:
        why = client.connect(timeout)
        if why:
            return False, why
        return client.set(policy, timeout)
