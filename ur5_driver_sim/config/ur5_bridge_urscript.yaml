# Parameters of ur5_bridge with the urscript backend: a real UR5 through ur-rtde.
# Load with --ros-args --params-file <this file> -p robot_ip:=<controller address>
# (vial_system --backend urscript --robot-ip ADDRESS does both). README, "Real robot".
ur5_bridge:
  ros__parameters:
    backend: urscript
    robot_ip: ''                 # the controller's address; required
    rtde_frequency: -1.0         # [Hz] -1 = the controller's rate (125 CB3, 500 e-Series)
    # tool0 -> TCP as set on the pendant (Installation > TCP) [x, y, z, rx, ry, rz] (m, rad):
    # the 2F-85's grasp point 0.15 m out of the flange (the simulated cell's TCP). The bridge
    # refuses to move while the controller's TCP pose and FK(q, tcp_offset) disagree.
    tcp_offset: [0.0, 0.0, 0.15, 0.0, 0.0, 0.0]
    tcp_tolerance: 0.002         # [m] allowed disagreement of the two
    payload_mass: -1.0           # [kg] setPayload at connection; < 0 keeps the pendant's
    payload_cog: [0.0, 0.0, 0.0] # [m] in tool0
    # The TCP workspace box in base_link (the controller's base frame) [m]: measure it on the
    # bench with the pendant; every goal outside it is refused, and the arm is stopped when
    # the TCP leaves it by more than workspace_margin. Default: the simulated cell's bench
    # (the racks, the pick-up and the home pose) with the fingers at least 5 mm above it.
    workspace_min: [-0.70, -0.55, 0.005]
    workspace_max: [-0.05, 0.25, 0.60]
    workspace_margin: 0.005      # [m]
    max_tool_speed: 0.25         # [m/s] an unhurried lab cell (the UR5's own limit is 1 m/s)
    max_tool_acceleration: 1.2   # [m/s^2] URScript's movel default
    force_limit: 140.0           # [N] /ur5/wrench force that stops the arm (below the CB3's
                                 # 150 N default protective stop)
    stop_deceleration: 2.0       # [m/s^2] /ur5/stop and cancel
    rtde_timeout: 0.1            # [s] RTDE silent this long during a move: stop, abort
    heartbeat_timeout: 0.2       # [s] an armed monitor silent this long in a guarded move: stop
    controller_watchdog_rate: 2.0  # [Hz] the controller stops the program below this rate:
                                   # 0.5 s for a bridge that died (5 Hz was missed at rest
                                   # by a bridge starved on a loaded 2-core host)
    guard_wait: 3.0              # [s] a guarded move waits this long for an armed monitor
    guarded_gain: 5.0            # [1/s] position correction of a guarded speedL
    reconnect_period: 1.0        # [s] retry a controller that is gone
    gripper.port: 63352          # the Robotiq URCap socket on the controller
    gripper.activate: true       # activate at connection (the fingers open and close once)
    # The POS register <-> opening pair, calibrated by closing on gauge blocks; 2F-85 manual:
    # 0 fully open (85 mm), 255 fully closed.
    gripper.position_open: 0
    gripper.width_open: 0.085
    gripper.position_closed: 255
    gripper.width_closed: 0.0
    gripper.speed_default: 0.05  # [m/s]
    gripper.force_default: 60.0  # [N]
