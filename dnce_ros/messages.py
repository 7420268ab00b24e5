"""
Conversions between ROS messages and the numpy vectors of the task registry, and QoS.

Wire formats (standard types only, so pip users need no message build):
- ``observation`` and ``action``: sensor_msgs/JointState, ``name`` = one label per component
  (from the task registry), ``position`` = the values, ``header.stamp`` = sim time. An action's
  stamp is the stamp of the observation it answers.
- ``goal``: geometry_msgs/PoseStamped in frame ``world``; only the position is used.
- ``episode_end``: diagnostic_msgs/DiagnosticArray, stamp = the final observation's stamp, one
  status named ``episode`` with keys episode, steps, success, reason, final_distance.
"""
from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

WORLD_FRAME = 'world'

# Lockstep control must not lose a message: reliable, a short queue.
CONTROL_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
# Goals are latched: a node that starts late still receives the current goal.
GOAL_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
EVENT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)


def time_from_seconds(seconds: float) -> Time:
    nanoseconds = int(round(seconds * 1e9))
    return Time(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def stamp_key(stamp: Time) -> int:
    """Return a hashable, exact form of a stamp, to pair observations with actions."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def vector_message(values: np.ndarray, labels, stamp: Time) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(labels)
    msg.position = [float(v) for v in values]
    return msg


def vector_from_message(msg: JointState, expected: int, what: str) -> np.ndarray:
    """Return the values of an observation/action message; ValueError names what is wrong."""
    values = np.asarray(msg.position, dtype=np.float64)
    if values.shape != (expected,):
        raise ValueError(f'{what} has {values.size} values, expected {expected}')
    if not np.all(np.isfinite(values)):
        raise ValueError(f'{what} contains non-finite values')
    return values


def goal_position_from_pose(msg: PoseStamped) -> np.ndarray:
    """Return the commanded position; ValueError names the problem (frame, NaN/inf)."""
    if msg.header.frame_id != WORLD_FRAME:
        raise ValueError(f'goal frame is {msg.header.frame_id!r}, expected {WORLD_FRAME!r}')
    p = msg.pose.position
    xyz = np.array([p.x, p.y, p.z], dtype=np.float64)
    if not all(math.isfinite(v) for v in xyz):
        raise ValueError(f'goal position {xyz.tolist()} is not finite')
    return xyz


def pose_message(position, stamp: Time, frame: str = WORLD_FRAME) -> PoseStamped:
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in position)
    msg.pose.orientation.w = 1.0
    return msg


def episode_end_message(stamp: Time, episode: int, steps: int, success: bool, reason: str,
                        final_distance: float, hardware_id: str = '') -> DiagnosticArray:
    status = DiagnosticStatus(
        level=DiagnosticStatus.OK if success else DiagnosticStatus.WARN,
        name='episode', message=reason, hardware_id=hardware_id,
        values=[KeyValue(key='episode', value=str(episode)),
                KeyValue(key='steps', value=str(steps)),
                KeyValue(key='success', value=str(bool(success)).lower()),
                KeyValue(key='reason', value=reason),
                KeyValue(key='final_distance', value=f'{final_distance:.6f}')])
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = stamp
    return msg


def parse_episode_end(msg: DiagnosticArray) -> dict:
    """Invert episode_end_message into a dict of typed values."""
    values = {kv.key: kv.value for kv in msg.status[0].values}
    return {'stamp': stamp_key(msg.header.stamp), 'episode': int(values['episode']),
            'steps': int(values['steps']), 'success': values['success'] == 'true',
            'reason': values['reason'], 'final_distance': float(values['final_distance'])}
