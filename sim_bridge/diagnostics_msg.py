"""A diagnostics.Report as the diagnostic_msgs/DiagnosticArray that /diagnostics carries: the one ROS
step of the bridge's and the policy node's diagnostics (their content is sim_bridge.diagnostics')."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from .diagnostics import Report


def diagnostic_array(report: Report, stamp_ns: int) -> DiagnosticArray:
    """One DiagnosticStatus (level, name, message, hardware_id, values) in an array stamped `stamp_ns`
    (the publishing node's clock: sim time for the bridge and for a policy node with use_sim_time)."""
    st = DiagnosticStatus(level=bytes([report.level]), name=report.name, message=report.message,
                          hardware_id=report.hardware_id, values=[KeyValue(key=k, value=v) for k, v in report.values])
    msg = DiagnosticArray(status=[st])
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return msg
