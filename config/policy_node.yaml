# ros2 run dnce_ros policy_node --ros-args --params-file config/policy_node.yaml
# (for a namespaced robot use the node's full name, e.g. /robot_1/policy_node, or /**)
/**/policy_node:
  ros__parameters:
    task: fetch_reach        # sim_bridge.tasks.TASKS
    checkpoint: ""           # empty: the checkpoint shipped for the task
    device: cpu              # cpu (numpy, lowest latency) | cuda | auto
    deterministic: true      # policy mode; false samples the stochastic actor
