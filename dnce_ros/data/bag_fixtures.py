"""
Synthetic bags for tests and benchmarks: random-action rollouts written as sim_bridge sends them.

No ROS is needed: messages are built and serialized with ``rosbags``.
"""
from __future__ import annotations

from sim_bridge import wire
from dnce_ros.data.bag_topics import TOPIC_TYPES, join, learner_topics, typestore
from dnce_ros.data.bag_writer import BagWriter


def write_rollout_bag(path, spec, rollouts, storage: str = 'mcap', namespace: str = '',
                      start_ns: int = 0) -> int:
    """
    Write episodes as sim_bridge sends them (no ROS needed): return the message count.

    ``rollouts`` is a list of (states (T+1, S), actions (T, A), goal xyz or None). Stamps are
    sim time: one control step apart, the next episode one step after the terminal state.
    """
    from rosbags.typesys.stores.ros2_jazzy import (builtin_interfaces__msg__Time as Time,
                                                   diagnostic_msgs__msg__DiagnosticArray as DA,
                                                   diagnostic_msgs__msg__DiagnosticStatus as DS,
                                                   diagnostic_msgs__msg__KeyValue as KV,
                                                   geometry_msgs__msg__Point as Point,
                                                   geometry_msgs__msg__Pose as Pose,
                                                   geometry_msgs__msg__PoseStamped as PS,
                                                   geometry_msgs__msg__Quaternion as Quat,
                                                   sensor_msgs__msg__JointState as JS,
                                                   std_msgs__msg__Header as Header)
    import numpy as np

    store = typestore()
    writer = BagWriter(path, [(t, msgtype, wire.LEARNER_TOPICS[kind][1])
                              for t, kind, msgtype in learner_topics([namespace])], storage)
    dt = int(round(spec.control_dt * 1e9))

    def header(k, frame=''):
        return Header(stamp=Time(sec=k // 1_000_000_000, nanosec=k % 1_000_000_000),
                      frame_id=frame)

    def vector(k, labels, values):
        return JS(header=header(k), name=list(labels), position=np.asarray(values, float),
                  velocity=np.zeros(0), effort=np.zeros(0))

    def put(kind, k, msg):
        writer.write(join(namespace, kind), log[0], store.serialize_cdr(msg, TOPIC_TYPES[kind]))
        log[0] += 1000

    log = [start_ns + 1]
    k = start_ns
    for episode, (states, actions, goal) in enumerate(rollouts):
        if goal is not None:
            put('goal', k, PS(header=header(k, 'world'), pose=Pose(
                position=Point(x=float(goal[0]), y=float(goal[1]), z=float(goal[2])),
                orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0))))
        for t in range(len(actions)):
            put('observation', k, vector(k, spec.state_labels, states[t]))
            put('action', k, vector(k, spec.action_labels, actions[t]))
            k += dt
        put('observation', k, vector(k, spec.state_labels, states[-1]))
        values = {'episode': str(episode), 'steps': str(len(actions)), 'success': 'false',
                  'reason': 'time_limit', 'final_distance': '0.0'}
        put('episode_end', k, DA(header=header(k), status=[DS(
            level=1, name='episode', message='time_limit', hardware_id=namespace,
            values=[KV(key=key, value=value) for key, value in values.items()])]))
        k += dt
    writer.close()
    return sum(writer.counts.values())


def random_rollouts(task: str, steps: int, seed: int = 0):
    """Episodes of uniformly random actions in the task's env (for tests and benchmarks)."""
    import numpy as np

    from sim_bridge import tasks
    spec = tasks.get_spec(task)
    env = tasks.make(task)
    rng = np.random.default_rng(seed)
    rollouts, done = [], 0
    while done < steps:
        obs, _ = env.reset(seed=seed + len(rollouts))
        states, actions = [obs[:spec.state_dim]], []
        for _ in range(min(spec.episode_steps, steps - done)):
            actions.append(rng.uniform(-1, 1, spec.action_dim))
            obs, *_ = env.step(actions[-1])
            states.append(obs[:spec.state_dim])
        done += len(actions)
        rollouts.append((np.array(states), np.array(actions), env.goal_position))
    return rollouts
