"""A wait set over a few subscriptions: the fast path of the bridge's and responder's loops.

rclpy's executors rebuild a wait set of every entity and walk Python generators for each
callback; that is most of the cost of a lockstep round trip. `Pump` waits on the given
subscriptions only, takes every message that is ready and hands it to the subscription's
own callback. Everything else of the node (services, parameter services) still goes
through an ordinary executor, spun without blocking between steps by the caller.
A message taken here is never seen by the executor, and vice versa: each message is
handled exactly once, by the same callback, whichever path takes it.

Uses rclpy's internal `_rclpy.WaitSet` (as `rclpy.wait_for_message` does); checked on
rclpy 7.1.6 (Jazzy).
"""

from __future__ import annotations

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy


class Pump:
    def __init__(self, node, subscriptions) -> None:
        self.subs = list(subscriptions)
        self._ws = _rclpy.WaitSet(len(self.subs), 0, 0, 0, 0, 0, node.context.handle)

    def pump(self, timeout_s: float) -> int:
        """Wait up to `timeout_s` for a message, then handle all that are ready; returns how many."""
        ws = self._ws
        ws.clear_entities()
        for s in self.subs:
            ws.add_subscription(s.handle)
        ws.wait(max(0, int(timeout_s * 1e9)))
        n = 0
        for s in self.subs:
            while True:
                taken = s.handle.take_message(s.msg_type, s.raw)
                if taken is None:
                    break
                s.callback(taken[0])
                n += 1
        return n
