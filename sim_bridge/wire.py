"""
The wire contract: every QoS profile, the topic table and the message conversions.

This one module is what sim_bridge, policy_node, learner_node, the recorder and the bag
readers agree on; it sits in the lowest layer (sim_bridge) so every node imports it without
climbing. It needs rclpy and the standard messages only.

Wire formats (standard types only, so pip users need no message build):
- ``observation`` and ``action``: sensor_msgs/JointState, ``name`` = one label per component
  (from the task registry), ``position`` = the values, ``header.stamp`` = sim time. An action's
  stamp is the stamp of the observation it answers.
- ``goal``: geometry_msgs/PoseStamped in frame ``world``; only the position is used.
- ``camera/image_raw`` and ``goal_image`` (image tasks): sensor_msgs/Image, ``rgb8``, row-major
  H x W x 3, frame ``camera``; the camera frame's stamp equals the observation's stamp.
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
from sensor_msgs.msg import Image, JointState

WORLD_FRAME = 'world'
CAMERA_FRAME = 'camera'


def _reliable(depth: int, latched: bool = False) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


# Lockstep control must not lose a message: reliable. The depth is the writer's history: a
# reliable reader that falls further behind than this (a busy learner or recorder on a loaded
# machine) misses samples, so it is deep; the lockstep itself never queues more than one.
CONTROL_QOS = _reliable(1000)
# Goals are latched: a node that starts late still receives the current goal.
GOAL_QOS = _reliable(1, latched=True)
STATE_QOS = _reliable(10)
EVENT_QOS = _reliable(100)

# Learner announcements (policy_update, collect): latched, the latest reaches late joiners.
UPDATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The learner's (and recorder's) subscriptions: compatible with the reliable publishers of
# observation, action and episode_end, with a reader queue deep enough that a learner busy
# for seconds loses nothing (samples wait in DDS, not in Python).
INGEST_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
# The recorder asks for the goals' history too, not only the latest.
GOAL_RECORD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)

# The learner's topics, per robot namespace: kind -> (rosbag2 type name, the publisher's QoS,
# stored in bags so that ``ros2 bag play`` offers the same). Recorder, learner and bag
# reader/writer all read this one table.
LEARNER_TOPICS = {
    'observation': ('sensor_msgs/msg/JointState', CONTROL_QOS),
    'action': ('sensor_msgs/msg/JointState', CONTROL_QOS),
    'goal': ('geometry_msgs/msg/PoseStamped', GOAL_QOS),
    'episode_end': ('diagnostic_msgs/msg/DiagnosticArray', EVENT_QOS),
}
# A robot's data is usable only with these (the goal is optional).
LEARNER_REQUIRED = ('observation', 'action', 'episode_end')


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


def pose_message(position, stamp: Time, frame: str = WORLD_FRAME,
                 orientation=None) -> PoseStamped:
    """Return a PoseStamped; ``orientation`` is a quaternion (w, x, y, z), identity if None."""
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in position)
    q = msg.pose.orientation
    if orientation is None:
        q.w = 1.0
    else:
        q.w, q.x, q.y, q.z = (float(v) for v in orientation)
    return msg


def image_message(image: np.ndarray, stamp: Time, frame: str = CAMERA_FRAME) -> Image:
    """Return an rgb8 sensor_msgs/Image of an (H, W, 3) uint8 array."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    height, width, channels = image.shape
    if channels != 3:
        raise ValueError(f'an rgb8 image has 3 channels, got {channels}')
    msg = Image(height=height, width=width, encoding='rgb8', is_bigendian=0, step=3 * width)
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    msg.data = image.tobytes()
    return msg


def image_from_message(msg: Image, shape) -> np.ndarray:
    """Return the (H, W, 3) uint8 array of an rgb8 image; ValueError names what is wrong."""
    height, width, channels = shape
    if msg.encoding != 'rgb8':
        raise ValueError(f"image encoding is {msg.encoding!r}, expected 'rgb8'")
    if (msg.height, msg.width) != (height, width):
        raise ValueError(f'image is {msg.height}x{msg.width}, expected {height}x{width}')
    row = width * channels
    if msg.step < row or len(msg.data) != msg.step * height:
        raise ValueError(f'image data has {len(msg.data)} bytes with step {msg.step}, expected '
                         f'{height} rows of at least {row} bytes')
    rows = np.frombuffer(bytes(msg.data), dtype=np.uint8).reshape(height, msg.step)
    return rows[:, :row].reshape(height, width, channels)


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
