# ros2 run dnce_ros sim_bridge --ros-args --params-file config/sim_bridge.yaml
/**/sim_bridge:
  ros__parameters:
    task: fetch_reach        # sim_bridge.tasks.TASKS
    mode: lockstep           # lockstep (one step per matching action) | realtime
    rate: 0.0                # realtime step rate in Hz; 0 = 1 / control_dt (25 Hz for Fetch)
    seed: 0                  # reset n uses seed + n
    max_episode_steps: 0     # 0 = the task's episode length (50 for fetch_reach)
    end_on_success: true
    auto_reset: false        # true for training: reset after every episode
    sample_goals: false      # true: sample a goal at each reset and publish it on goal
    resend_period: 0.2       # lockstep: re-send an unanswered observation after this many s
    action_timeout: 0.5      # realtime: zero motion once the last action is this old (runtime)
