# Reference scenario of the simulated vial-insertion cell (DESIGN.md section 5).
#
# This file is the schema of every scenario: a scenario file is merged over it, so it may only
# set keys that exist here, with values of the same type (ranges: ur5_driver_sim/scenario.py).
# Units are SI (m, kg, s, rad, N) unless the key name says otherwise (..._deg).
# Frames: base_link is the UR5 DH base frame (z up; at q = 0 the arm points along -x), and the
#   bench top is its z = 0 plane. Poses below are in base_link.
# Sources are named per value; "estimate" marks an engineering choice, with its reasoning.

physics:
  timestep: 0.001            # s; MuJoCo step. DESIGN.md 5: slot contacts seen stable at 1 ms
  control_period: 0.008      # s; the UR CB3 controller runs at 125 Hz (UR CB3 RTDE guide)
  integrator: implicitfast   # MuJoCo docs: recommended for position-controlled robots
  cone: elliptic             # DESIGN.md 5; elliptic friction cones (no pyramid bias in grasps)
  impratio: 10               # DESIGN.md 5; as Menagerie's robotiq_2f85: stiffer friction
  iterations: 50             # solver iterations; estimate (MuJoCo default 100; 50 converges)
  noslip_iterations: 5
  # MuJoCo's noslip post-solver (its docs: for grasping): without it soft friction lets the
  # vial creep up in a rubber grasp at a third of its friction limit (measured: 1.5 mm at
  # 38 N); with it the grasp holds until 2 mu F (about 110 N at 60 N), then slides
  multiccd: true             # several contact points per convex pair (vial bottom on a rim box)

bench:
  centre: [-0.35, -0.10]     # m; bench top centre (x, y); estimate: a 1.2 x 1.0 m lab bench
  size: [1.20, 1.00]         # m; top extent (x, y); the robot base stands on it at the origin
  thickness: 0.04            # m; worktop thickness (estimate; only visual)
  friction: 0.5              # 1; laminate on glass, estimate within handbook range 0.4-0.6

robot:
  # UR5 CB3 on the bench, its base_link at the origin (the bench top is z = 0).
  home_joint_positions: [-0.0229378, -1.6887611, 1.2374000, -1.1194353, -1.5707963, -0.0229378]
  # rad; IK (kinematics.inverse_nearest) of a top-down TCP at (-0.40, -0.10, 0.45) m, tool x
  # along base y: the TCP 0.45 m over the bench and the camera over the rack's pose range.
  tcp_offset: [0.0, 0.0, 0.150]
  # m; tool0 -> TCP (pad centre) translation. Menagerie robotiq_2f85 (pad centre about 0.142 m
  # above its base mount) plus the 8 mm UR coupling, rounded: 0.150 m.
  max_joint_speed_deg: 180.0   # deg/s; UR5 CB3 technical specifications, all joints
  max_tool_speed: 1.0          # m/s; UR5 CB3 technical specifications, tool speed
  link_masses: [3.7, 8.393, 2.275, 1.219, 1.219, 0.1879]
  # kg; shoulder, upper arm, forearm, wrist 1, 2, 3 links.
  # Source: ur_description, config/ur5/physical_parameters.yaml
  torque_limits: [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]
  # N m; UR joint sizes 3 (base, shoulder, elbow) and 1 (wrists); Menagerie universal_robots_ur5e
  servo_kp: [40000.0, 40000.0, 30000.0, 8000.0, 8000.0, 6000.0]
  # N m/rad; estimate: a stiff position servo (harmonic drives plus the UR's high-gain loop):
  # measured in this model about 70 N/mm at the TCP, so 20 N at the vial bottom moves the TCP
  # 0.3 mm. A softer arm lets a rim contact push the vial sideways into the slot
  servo_kv: [800.0, 800.0, 600.0, 80.0, 80.0, 60.0]
  # N m s/rad; estimate: about critical damping with the armature below; the cell feeds the
  # target velocity forward, so kv damps without making the arm lag behind a moving target
  armature: [0.1, 0.1, 0.1, 0.1, 0.1, 0.1]
  # kg m^2; reflected motor and gearbox inertia; Menagerie universal_robots_ur5e uses 0.1
  joint_damping: [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]   # N m s/rad; gearbox friction, estimate

gripper:
  # Robotiq 2F-85, modelled as two parallel prismatic fingers coupled 1:1 (the real linkage
  # keeps them symmetric), each a force-limited position servo. Grip axis: tool0 x.
  stroke: [0.0, 0.085]        # m; opening range. Robotiq 2F-85 datasheet
  force_range: [20.0, 235.0]  # N; grip force range. Robotiq 2F-85 datasheet
  speed_range: [0.02, 0.15]   # m/s; closing speed range. Robotiq 2F-85 datasheet
  force_default: 60.0         # N; estimate: firm enough to hold a glass vial through a push
  speed_default: 0.05         # m/s; estimate: an unhurried lab cell
  mass: 0.925                 # kg; Robotiq 2F-85 datasheet (with coupling: 0.925 kg)
  finger_kp: 40000.0          # N/m; estimate: the fingers stop within 6 mm of a blocked target
  finger_kv: 150.0            # N s/m; estimate: over-critical (critical is about 100 N s/m)
  finger_mass: 0.05           # kg; per finger (estimate; Menagerie: ~0.06 kg per linkage side)
  object_detection_gap: 0.001 # m; fingers stopped this far short of the target = object seen
  fingertips: rubber          # rubber | digit; the paper's visual and force runs used rubber
  fingertip_kinds:
    rubber:
      # Robotiq's standard fingertip: stiff, high-friction rubber.
      friction: [1.0, 0.01, 0.0001]
      # slide (1), torsion (m), roll (m). Rubber on glass 0.9-1.0 (handbook range; estimate)
      solref: [0.004, 1.0]        # s, 1; stiff (Menagerie robotiq_2f85 pads: 0.004 1)
      solimp: [0.99, 0.999, 0.0002, 0.5, 2.0]
      # MuJoCo's contact stiffness scales with the effective mass (a 6 g vial): dmax 0.999
      # keeps the pads' sink into the vial at 0.15 mm at 60 N, as a firm rubber tip does
      pad_size: [0.004, 0.022, 0.020]
      # m; thickness (grip axis), width (the pad's horizontal axis), height (tool axis).
      # Menagerie pad boxes are 22 mm wide; 20 mm of height grips the vial above the rack top.
      max_force: 235.0            # N; the rubber tip takes the gripper's full force
      shear_stiffness: 0.0        # N/m; 0: the pad is rigid along its face (a stiff rubber tip)
      shear_damping: 0.0          # N s/m
      rgba: [0.15, 0.15, 0.15, 1.0]   # black rubber (appearance only)
    digit:
      # DIGIT (Lambeta et al., 2020): silicone gel over a camera; lower friction, compliant.
      friction: [0.5, 0.002, 0.0001]
      # slide 0.5: the paper reports the gel slips where rubber holds (estimate)
      solref: [0.01, 1.0]         # s, 1; soft gel: 10 ms contact time constant (estimate)
      solimp: [0.9, 0.998, 0.001, 0.5, 2.0]
      # the gel yields about 1 mm at 40 N (DIGIT gel 1.5-2 mm thick; estimate)
      pad_size: [0.005, 0.020, 0.030]
      # m; the gel: 20 mm across (TACTO config_digit.yml) by 30 mm along the finger (issue 4;
      # the DIGIT's elastomer window). Its depth camera images the middle 20 x 15 mm
      # (cell_model.DIGIT_WINDOW; the DIGIT's sensing field is about 19 x 16 mm, Lambeta et
      # al., 2020). In the nominal grasp the gel reaches 5 mm above the vial top
      max_force: 40.0
      # N; the gel tip cannot take the 2F-85's full force (the paper: the DIGIT cannot grasp as
      # hard as the rubber); the cell clamps the finger force to this (estimate)
      shear_stiffness: 20000.0
      # N/m; the gel rides on a spring along the finger (tool z) under the load of what it
      # holds, as an elastomer layer shears before it slips: a silicone gel of shear modulus
      # 0.1-0.3 MPa (handbook range), 1.5-2 mm thick, over the band a vial presses gives 5-25
      # kN/m (estimate). So a vial loaded by a rim moves in the DIGIT's image before it slips
      # (bench/tactile_rim_latency.py: every rim press stops within 24 ms). 0 = the gel rigid
      # along its face (the model of the campaigns before 2026-12-17, docs/results.md): a
      # load that has not yet made the vial slip is then invisible to the tracker
      shear_damping: 20.0         # N s/m; about critical for the 12 g gel and armature (estimate)
      rgba: [0.75, 0.75, 0.8, 1.0]    # grey gel (appearance only)

vial:
  # A 4 mL-class screw-thread glass vial (15 x 45 mm, e.g. the common 15 x 45 mm 4 mL format).
  diameter: 0.015          # m; 4 mL vial catalogue dimension
  height: 0.045            # m; 4 mL vial catalogue dimension
  mass: 0.006              # kg; borosilicate glass 15 x 45 mm vial, about 6 g (estimate)
  friction: [0.3, 0.005, 0.0001]
  # slide glass on polypropylene about 0.3 (handbook range 0.2-0.4; estimate), torsion (m), roll
  solref: [0.002, 1.0]     # s, 1; glass and rack are hard: the shortest safe time constant (2 dt)
  solimp: [0.99, 0.9999, 0.0002, 0.5, 2.0]
  # near-hard (dmax 0.9999): with MuJoCo's mass-scaled softness a 6 g vial pushed with 100 N
  # would otherwise sink mm into a rim box and be pushed sideways into the hole (measured);
  # used for every contact of the vial with the racks and the bench
  rgba: [0.85, 0.92, 1.0, 0.25]   # glass: transparent in the camera (low alpha)
  nominal_grasp_depth: 0.010
  # m; TCP this far below the vial top in the nominal grasp: the pads' top is flush with the
  # vial top, so V_h (TCP to vial bottom) is 0.035 m and the fingers clear neighbouring vials

pickup_rack:
  # The rack the vial is collected from, at a known pose outside the home camera view.
  position: [-0.20, -0.40]   # m; centre of its top face (x, y); estimate, within reach
  yaw: 0.0                   # rad; its row runs along base x, across the home grip axis
  columns: 3                 # the vial to pick sits in slot 0, static vials in the others
  pitch: 0.028               # m; slot centre distance = hole + 2 walls
  slot_diameter: 0.020
  # m; a loose rack for loading by hand (20 mm holes, 2.5 mm radial clearance to the 15 mm
  # vial; the paper: lab racks have "comparatively large" tolerance): the vial's place in it
  # is the in-grasp error along the pad (errors.pickup_offset_max)
  wall: 0.004                # m
  height: 0.020              # m; top face above the bench
  plate_thickness: 0.004     # m; slot floor above the bench
  border: 0.008              # m; frame around the slots

target_rack:
  rows: 4                  # estimate: a 24-place rack for 4 mL vials (rows along rack y)
  columns: 6               # 4 x 6 = 24 slots
  pitch: 0.025             # m; slot centre distance = hole + 2 walls, so the rings touch
  slot_diameter: 0.017     # m; DESIGN.md 5: a 17 mm hole for the 15 mm vial (1 mm radial)
  wall: 0.004              # m; DESIGN.md 5: 4 mm wall of 12 boxes around each hole
  height: 0.020            # m; nominal top face above the bench (what the robot is told)
  plate_thickness: 0.004   # m; slot floor above the bench: slots 16 mm deep
  chamfer: 0.00075
  # m; 45 deg lead-in at the rim (radial = vertical size), a moulded rack's edge break
  # (estimate); 0 for a sharp rim. Measured with the whole graph (vial_trials, scene seeds
  # 2000-2019, 20 trials each): with this lead-in the visual baseline's blind descent, which
  # pushes on to its depth (about 120 N, the vial sliding up in the grasp), got the vial in 19
  # times in 20 (the paper: 49 %): a vial released onto the lead-in slides in. With a sharp
  # rim the visual baseline still got 16 in 20, and the force method's search (S = 2.5 mm, a
  # lattice that can leave every point 1.77 mm from the centre) exhausted its 25 attempts on
  # some scenes. The lowering-only capture radii below do not describe a pushed, released
  # vial. Kept at 0.75 mm until the visual baseline's blind descent is modelled closer to the
  # paper (issue 5 note). Measured in this
  # model (vial lowered at 20 mm/s in the rubber grasp, 8 directions, the share that went in
  # by offset from the slot centre): 1.0 mm 7/8, 1.25 mm 6/8, 1.5 mm 5/8, 1.75 mm 4/8,
  # 2.0 mm 3/8, 2.25 mm 2/8, from 2.5 mm none (it lands on the rim): c is about 1.75 mm,
  # radial clearance 1 mm + lead-in 0.75 mm. (A sharp rim: about 1.5 mm, none from 2.25 mm;
  # a 1 mm lead-in: about 2.5 mm.)
  border: 0.008            # m; frame around the slot grid
  friction: 0.3            # 1; polypropylene rack (handbook range 0.2-0.4 on glass; estimate)
  occupied_fraction: 0.5   # share of slots holding a vial; at least one slot stays vacant
  x_range: [-0.58, -0.40]  # m; rack centre x range: in reach, and the whole rack in view
  y_range: [-0.24, 0.04]   # m; from home (camera footprint about 0.42 x 0.56 m at the rack)
  yaw_range: [-0.7853982, 0.7853982]   # rad; +-45 deg
  rgba: [0.92, 0.92, 0.9, 1.0]         # white polypropylene
  floor_rgba: [0.25, 0.3, 0.35, 1.0]   # dark slot floor: holes read as dark discs

camera:
  # Intel RealSense D415 colour stream at 640 x 480 on the wrist (the paper's setup).
  width: 640               # px
  height: 480              # px
  fx: 615.0                # px; D415 colour at 640 x 480 (librealsense reports about 615)
  fy: 615.0                # px; D415 datasheet: colour VFOV 42.5 deg -> fy = 240/tan(21.25 deg)
  cx: 320.0                # px; principal point at the image centre (rendered so)
  cy: 240.0                # px
  mount_xyz: [0.0, -0.09, 0.04]
  # m; tool0 -> camera_color_optical_frame: beside the gripper (the paper: "on the bottom of
  # the wrist"), 90 mm off the tool axis so the fingers stay out of view (estimate)
  mount_rpy: [0.0, 0.0, 0.0]
  # rad; optical frame axes = tool0 axes: z forward along the tool axis, x right, y down
  rate: 5.0                # Hz; publish rate (the bridge's camera_rate parameter defaults to it)
  near: 0.01               # m; near clip plane
  far: 3.0                 # m; far clip plane

calibration_board:
  # A ChArUco board lying on the bench for the hand-eye calibration (vial_calibrate_hand_eye,
  # scenario hand_eye_calibration); not in the cell while enabled is false. OpenCV's
  # cv2.aruco.CharucoBoard pattern printed on A4 (297 x 210 mm): 8 x 6 squares of 28 mm is
  # 224 x 168 mm of pattern, inside a white margin, glued flat on a 3 mm board. It must match
  # the calibration's board file (vial_perception/config/charuco_board.yaml).
  enabled: false               # the reference cell has no board on its bench
  squares: [8, 6]              # squares along the board's x (its long side) and y
  square_length: 0.028         # m; chessboard square
  marker_length: 0.021         # m; ArUco marker inside each white square
  dictionary: DICT_5X5_100     # cv2.aruco predefined dictionary of the markers
  margin: 0.010                # m; white paper around the pattern
  thickness: 0.003             # m; the board's top face above the bench
  texture_px_per_m: 6000       # texels per metre of the printed pattern (6 per mm)
  # Board centre and yaw, drawn per reset from the reset seed: the calibration does not know
  # them. Within the home camera's view (footprint about 0.42 x 0.56 m at the bench).
  x_range: [-0.52, -0.46]      # m
  y_range: [-0.14, -0.06]      # m
  yaw_range: [-0.5236, 0.5236] # rad; +-30 deg

wrench:
  # The CB3's TCP force estimate from joint currents (no F/T sensor). The cell reports the ideal
  # external wrench; ur5_driver_sim.wrench_model adds this offset and noise:
  #   f = f_true + offset_bias + offset_pose_amplitude * (sin(q2+q3+q4), cos(q2+q3), sin(q1-q5))
  #       - payload_error * g * z + N(0, noise_std^2) per axis   (q1..q6 = joint angles)
  noise_std: 3.6
  # N per axis at 125 Hz; UR forum "Internal Force Sensor properties" (UR5, get_tcp_force):
  # standard deviation 3.6 N; the mean of one second (125 samples) has 0.32 N
  torque_noise_std: 1.8
  # N m; estimate: the force's std/precision ratio (3.6/10) times the 5 N m torque precision
  precision: 10.0          # N; UR CB3 force precision +-10 N (UR forum, same thread)
  torque_precision: 5.0    # N m; UR CB3 torque precision +-5 N m (UR forum, same thread)
  offset_bias: [6.0, -4.0, 14.0]
  # N; pose-independent part of the static offset. Estimate: with the pose terms it gives a
  # static reading of 15.7-17.5 N at top-down poses over the workspace (17.4 N at home), each
  # axis within the +-10 N precision; the paper's 20 % rule then trips at a 3.1-3.5 N change
  # of the one-second mean, ten times its 0.32 N noise, yet only once the arm has pushed on a
  # rim for a while (DESIGN.md 5)
  offset_pose_amplitude: [3.0, 2.0, 4.0]
  # N; pose-dependent part (gravity and friction model error of the wrist and elbow); estimate
  payload_error: 0.1
  # kg; payload set 0.1 kg off the true gripper + vial (about 10 % of 0.925 kg); estimate

errors:
  # Placement error budget (DESIGN.md 5). A Gaussian placement error of std s per axis lands in
  # a slot of capture radius c with probability 1 - exp(-c^2 / (2 s^2)); 49 % (the paper's
  # visual first-time success) needs s = 0.86 c, about 1.5 mm for c = 1.75 mm (target_rack.
  # chamfer). Most of s must survive the close-up image (the paper's force method skips it
  # and still had 40 %): a hand-eye translation bias (the same at every distance) and the
  # vial's place in the grasp, not pixel noise, and little hand-eye rotation (its error grows
  # with the distance, so it is what the close-up removes).
  #   per axis at the 0.2 m close-up: bias sqrt(1.1^2 + (1.2e-3 * 200)^2) = 1.13 mm, fixed per
  #   campaign; in-grasp 1.25 mm along the pad, random per trial; pixels about 0.3 mm.
  # A Monte Carlo of this budget through the measured capture curve (300 campaign seeds):
  # visual baseline first-time success 49 % mean (10-90 %: 25-71 %, the bias decides), the
  # force method's first descent (home image, 0.55 m) 43 %. The paper calibrated once, so a
  # campaign is one bias draw: the seed below draws a typical one (|bias| 1.28 mm, the median
  # is 1.36 mm) and gives 48.5 % visual, 41 % force in that model. The full pipeline did not
  # follow that model with the 0.75 mm lead-in (visual 19 of 20: see target_rack.chamfer);
  # the rates of the reference scenario are those measured by the campaign (docs/results.md).
  seed: 297                    # campaign seed of the hand-eye calibration error (drawn once)
  hand_eye_translation_std: 0.0011
  # m per axis; a wrist-camera hand-eye calibration (Tsai-Lenz class) leaves 1-2 mm (estimate)
  hand_eye_rotation_std: 0.0012
  # rad per axis (0.07 deg); moves the aim 0.24 mm at 0.2 m and 0.66 mm at 0.55 m (estimate)
  rack_height_std: 0.001
  # m; true minus nominal top face, drawn per reset: a rack measured by hand, its feet, the
  # bench (estimate). Lateral error it makes = dz times the ray slope: small near the image
  # centre (the close-up), up to 0.5 dz at the home image's corners
  repeatability: 0.000028
  # m, std per axis of each move's goal. UR5 spec: repeatability +-0.1 mm, read as ISO 9283
  # RP = mean + 3 std of the distance, which is 3.6 std per axis
  pickup_offset_max: 0.0025
  # m; the vial rests anywhere within this radius of its pick-up slot's centre (uniform on
  # the disc), drawn per reset: the slot's radial clearance (20 - 15 mm) / 2. The fingers
  # centre it along the grip axis; along the pad it stays: the in-grasp error (std 1.25 mm)
