# Default parameters of ur5_bridge (load with --ros-args --params-file <this file>).
ur5_bridge:
  ros__parameters:
    backend: mujoco              # 'mujoco' (simulated cell); a real UR5: ur5_bridge_urscript.yaml
    scenario: reference          # name in config/scenarios/ or a path to a scenario YAML
    seed: 0                      # scene seed at start; later scenes come from /sim/reset
    real_time_factor: 1.0        # simulated s per wall s; 0 = as fast as the host allows
    publish_clock: true          # /clock; every node runs with use_sim_time in simulation
    clock_rate: 125.0            # /clock [Hz of simulated time]; 125 = every control tick
                                 # (each message costs each use_sim_time node ~0.5 ms of CPU)
    camera_rate: 5.0             # wrist camera [Hz of simulated time]; 0 = off; the image is
                                 # rendered only while subscribed (camera_info always)
    camera_trigger: false        # true: only the due frame after each /camera/trigger request
                                 # is rendered (vial_system sets it: its readers ask)
    truth_rate: 25.0             # /sim/truth [Hz of simulated time]
    digit_rate: 60.0             # each DIGIT [Hz of simulated time] with DIGIT fingertips; 0 = off
    lockstep: true               # hold simulated time until armed monitors caught up
    lockstep_timeout: 2.0        # [s wall] an armed monitor silent this long stops the arm
    max_tool_speed: 1.0          # [m/s] UR5 CB3 spec, tool speed
    max_tool_acceleration: 2.5   # [m/s^2] our cap for an unhurried lab cell
    stop_deceleration: 2.0       # [m/s^2] /ur5/stop and cancel, like stopl(a)
    protective_force: 150.0      # [N] UR5 CB3 default safety limit on TCP force
    guard_wait: 3.0              # [s wall] a guarded move waits this long for an armed monitor
                                 # (1 s was once too short on a loaded host: the arming heartbeat
                                 # arrived after the refusal)
    hold_timeout: 30.0           # [s wall] time held by /sim/hold with no command this long runs
                                 # free again (its client is gone)
    contact_log: ''              # a file: a JSON line a guarded move (contact onset, stop, rest,
                                 # peak force), for bench/stop_latency.py --trial; '' = off
