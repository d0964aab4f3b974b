"""QoS profiles of ``stereo_node`` (REP-2003).

Subscriptions use SensorData QoS (best effort, keep last 5): a best-effort subscriber receives
from best-effort cameras and from reliable bag players alike, a reliable one receives nothing
from the former. ``use_system_default_qos`` switches them to the RMW's defaults, as in
``stereo_image_proc`` (with Fast DDS a reader's default is still best effort), and every
endpoint accepts ``qos_overrides.<topic>.<publisher|subscription>.{history,depth,reliability}``
parameters at start-up (rclpy's ``QoSOverridingOptions``), e.g.
``-p qos_overrides./left/image_rect.subscription.reliability:=reliable``.
Outputs are reliable with depth 1, like ``stereo_image_proc``: any subscriber gets the newest
result and a slow one does not make the node queue old frames.
"""

from __future__ import annotations

import copy

from rclpy.qos import (
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
    qos_profile_system_default,
)
from rclpy.qos_overriding_options import QoSOverridingOptions

__all__ = [
    'DIAGNOSTICS_QOS',
    'input_qos',
    'output_qos',
    'overriding_options',
]

# diagnostic_aggregator and rqt_robot_monitor subscribe reliably.
DIAGNOSTICS_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE
)


# rclpy writes qos_overrides into the profile object it is given: every endpoint that accepts
# overrides needs a fresh one, or one topic's override would leak into the endpoints created
# after it (and into rclpy's shared profiles).
def input_qos(*, use_system_default: bool = False) -> QoSProfile:
    """A fresh copy of the profile of the four input subscriptions."""
    return copy.copy(
        qos_profile_system_default if use_system_default else qos_profile_sensor_data
    )


def output_qos() -> QoSProfile:
    """A fresh profile for each output publisher: reliable, keep last 1."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE
    )


def overriding_options() -> QoSOverridingOptions:
    """Allow history, depth and reliability to be overridden through parameters."""
    return QoSOverridingOptions.with_default_policies()
