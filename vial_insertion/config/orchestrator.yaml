# Default parameters of the orchestrator's trial workflow (vial_insertion.workflow.TrialConfig),
# for the reference cell (ur5_driver_sim/config/scenarios/reference.yaml). Load with
# workflow.load_config(path), or with --ros-args --params-file <this file> for the node.
# Units: m, m/s, m/s^2, s, N. Poses are TCP poses in base_link (the TCP is the pad centre,
# /ur5/tcp_pose); orientations are quaternions (x, y, z, w) and must point the tool down.
# Heights over the rack are clearances of the vial's bottom above the rack top r_z.
# A bad value or an unknown key is refused with a message naming the key.
orchestrator:
  ros__parameters:
    home:
      position: [-0.40, -0.10, 0.45]      # the scenario's home joints (FK): camera over the bench
      orientation: [0.7071068, 0.7071068, 0.0, 0.0]   # top-down, tool x along base y
    pickup:
      position: [-0.228, -0.40, 0.039]
      # the pick-up rack's slot 0 at (-0.20 - 0.028, -0.40); vial bottom on its 4 mm floor,
      # top at 0.049 m; the nominal grasp holds the TCP 10 mm below the vial top
      orientation: [0.7071068, 0.7071068, 0.0, 0.0]   # kept by every move after the grasp
      approach_height: 0.08               # above the grasp, where the pick starts and ends
    vial:
      grip_height: 0.035                  # V_h: TCP to the vial's bottom (45 mm vial - 10 mm)
      diameter: 0.015
    rack:
      height: 0.020                       # r_z: nominal rack top (what the detector assumes)
      table_z: 0.0                        # the bench; the safety height is r_z / 2 above it
      placed_margin: 0.005
      # BEYOND THE PAPER (0 = its test GRIP_z >= r_z + V_h): the vial's bottom must be 5 mm
      # below r_z to count as placed; 5 std of the scenario's rack-height error, so a rim hit
      # on a rack lower than nominal, or the arm's overtravel after a stop, is not released
    heights:
      transit_clearance: 0.10             # moves over the bench: well above every vial top
      approach_clearance: 0.035
      # where each descent starts and the search moves sideways: above the 29 mm that vials in
      # neighbouring slots stand over the rack top (45 mm vial in a 16 mm deep slot)
      descent_depth: 0.010                # descent target below r_z: inside the 16 mm slot
    motion:
      # The paper keeps the target velocity the same for every modality; an unhurried lab cell.
      speed: 0.25
      acceleration: 1.2
      pick_speed: 0.05                    # down to and up from the grasp
      pick_acceleration: 0.5
      descent_speed: 0.02                 # insertion descents (DESIGN 5: rim seen in 20-40 ms)
      descent_acceleration: 0.5           # visual and tactile descents
      slow_approach_clearance: 0.0
      # BEYOND THE PAPER (0 = its one-speed descent): vial bottom above r_z where a guarded
      # descent slows to slow_descent_speed (3 mm: three of the scenario's 1 mm rack-height std)
      slow_approach_depth: 0.0
      # BEYOND THE PAPER (0 = slow down to the target): vial bottom below r_z where a slowed
      # descent speeds up again, past every lead-in (3 mm: the rack-height error again)
      slow_descent_speed: 0.005
    gripper:
      force: 60.0                         # N; the scenario's default grip (DIGIT pads clamp it)
      release_width: 0.022
      # opens 3.5 mm each side of the 15 mm vial; the 4 mm pads then stay 2.5 mm clear of the
      # vials in slots 25 mm away along the grip axis (a full 85 mm open would hit them)
      drop_tolerance: 0.002               # fingers closing 2 mm past the grasp width: dropped
    force:
      descent_acceleration: 0.1           # the force method's lower acceleration (the paper)
      settle_time: 1.2                    # at rest before zeroing: the monitor's 1 s FIFO + margin
    compliant:
      # BEYOND THE PAPER: the compliant modality's descents in the controller's force mode
      # (modalities/compliant.py; the mujoco backend's ur5_driver_sim/force_mode.py)
      set_force: 8.0                      # N; peak contact 14-17 N on a rim at 4 mm/s (measured)
      speed: 0.004                        # from slow_clearance to slow_depth
      slow_clearance: 0.003               # three of the scenario's 1 mm rack-height std
      slow_depth: 0.003
      # slow from slow_clearance above r_z to slow_depth below it, where the lead-in is met;
      # at the descent speed above and below (a vial that deep is in the hole)
      search_spacing: 0.00225
      # a force-mode descent took the vial in from 1.5 mm off a slot's centre 8 times in 8,
      # 1.75 mm 4 in 8, 2 mm never (bench/force_mode_capture.py, 2026-12-24); the
      # hexagonal lattice at 2.25 mm leaves no point farther than 1.30 mm (S / sqrt(3))
      search_strategy: hexagonal
    tactile:
      grasp_raise: 0.006
      # BEYOND THE PAPER: the DIGIT modalities grasp the vial 6 mm higher (TCP 4 mm below its
      # top, V_h 41 mm): the top edge then lies 3.5 mm inside the sensor's 15 mm tall image, so
      # a vial pushed up the gel by a rim shows the slide (digit_tracker slip_threshold)
      in_hand_correction: true
      # the paper: at rest above each point the vial's place along the pad, through the
      # tactile calibration, moves the TCP so that the vial's axis lands on the point
      max_in_hand_offset: 0.008           # a larger tracked offset ends the trial (error)
      search_spacing: 0.00125
      # BEYOND THE PAPER: S of the DIGIT modalities' search (0 = search.spacing). Their stop
      # comes at about 15 N, before the 0.75 mm lead-in can guide the vial in: a slot takes
      # only descents within about 1 mm of its centre (bench/tactile_capture.py), and the
      # paper's 2.5 mm lattice leaves points 1.77 mm from any slot centre. 1.25 mm leaves
      # none farther than 0.88 mm; 25 attempts still reach 2.5 mm out (envelope 2)
    visual:
      close_up_distance: 0.20             # camera height over r_z for the second image
      camera_offset: [0.0, -0.09, -0.11]
      # nominal hand-eye: the optical centre in the TCP frame (tool0 -> camera [0, -0.09, 0.04]
      # minus tool0 -> TCP [0, 0, 0.15]), as rack_detector's camera_mount_xyz / tcp_offset_xyz
      camera_rpy: [0.0, 0.0, 0.0]         # optical frame in the TCP frame, as camera_mount_rpy
      # (R = Rz Ry Rx); a tilted camera is aimed so that its axis meets the target. In
      # simulation vial_system sets both from the scenario's camera.mount_xyz / mount_rpy
    search:
      spacing: 0.0025                     # S, the paper's 2.5 mm
      strategy: envelope
      # the paper's; beyond it: coarse_to_fine, and hexagonal (a triangular lattice: with S up to
      # sqrt(3) times a slot's measured capture radius it leaves no hole, where the square one
      # needs S up to sqrt(2) times it; 18 descents reach sqrt(3) S)
      use_planner: false                  # true: ask /search_planner/plan (the same points)
      # BEYOND THE PAPER, strategy stop_height (vial_insertion/stop_height_search.py): no
      # lattice; each next point from where and how high the failed descents stopped, a vial
      # on the lead-in stopping lower the nearer it was. Its model (m), measured for the
      # tactile stop on the reference rack (bench/tactile_capture.py, docs/benchmarks.md):
      capture_radius: 0.001               # a descent this near the slot's centre goes in
      lead_in: 0.0008
      # the lead-in's width as the stop sees it: fitted to the stop heights of the capture bench
      # at 3 mm/s (depth = c + w - d within 0.04 mm from 1.13 to 2 mm off; the drawing's
      # chamfer is 0.75 mm, the vial's bottom edge adds the rest)
      target_std: 0.001                   # the aim's error per axis (before a learned offset)
      rack_height_std: 0.001              # the rack top's height tolerance (DESIGN.md 5)
      height_noise: 0.0001                # a stop height's scatter about the model
    aim:
      learn_offset: false
      # BEYOND THE PAPER (false = the paper): aim at the detection plus the offset learned from
      # this modality's earlier trials: where the vial went in less where it was aimed
      # (vial_insertion.aim_offset; the node's aim_offset_file, beside the hand-eye calibration
      # by default; forgotten with /insertion/reset_aim_offset)
    trial:
      max_attempts: 25
      # descents a guarded method may make: the first plus the envelopes E = 1, 2 (8 + 16
      # points, 5 mm out along each axis); the paper's force method plateaued after 4
      timeout: 600.0                      # s of simulated time per trial; 0 = none
