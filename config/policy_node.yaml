# ros2 run dnce_ros policy_node --ros-args --params-file config/policy_node.yaml
# (for a namespaced robot use the node's full name, e.g. /robot_1/policy_node, or /**)
/**/policy_node:
  ros__parameters:
    task: fetch_reach        # sim_bridge.tasks.TASKS
    checkpoint: ""           # empty: the checkpoint shipped for the task (runtime: hot swap)
    device: cpu              # cpu (numpy, lowest latency) | cuda | auto
    deterministic: true      # policy mode; false samples the stochastic actor (runtime)
    autostart: true          # configure + activate at start; false: wait for lifecycle calls
    observation_source: observation   # observation | standard_topics (ee_pose + joint_states)
    goal_timeout_steps: 0    # states before an unreached goal times out; 0 = episode length
    final_approach_radius: 0.05   # m: last leg straight onto the goal (end-effector goals); 0 = off (runtime)
    max_speed: 1.0           # cmd_twist speed limit, m/s (runtime)
    stale_timeout: 1.0       # s without observations during a goal -> /diagnostics WARN
    forecast_every: 1        # reach_forecast every N steps (and at each new goal); 0 = off
    reject_unreachable: false   # refuse goals with P(reach) < min_reach_probability (runtime)
    min_reach_probability: 0.5  # below it a new goal draws a warning (runtime)
    # workspace_min: [1.14, 0.55, 0.34]   # cmd_twist box in world (m); unset = goal space
    # workspace_max: [1.54, 0.95, 0.74]   # grown by 5 cm (runtime)
