# Default parameters of rack_detector (load with --ros-args --params-file <this file>).
# In simulation run it with -p use_sim_time:=true, as every node of the cell.
# Camera mount, tool offset and rack match ur5_driver_sim's reference scenario
# (camera.mount_xyz / mount_rpy, robot.tcp_offset, target_rack.height / slot_diameter / pitch):
# the NOMINAL hand-eye calibration; the simulated camera carries an error on top of it.
rack_detector:
  ros__parameters:
    weights: ''                          # '' = share/vial_perception/weights/slot_classifier.pt
    rack_height: 0.020                   # [m] nominal r_z, rack top in base_link
    slot_diameter: 0.017                 # [m] hole diameter
    slot_pitch: 0.025                    # [m] slot centre distance (bounds without neighbours)
    camera_mount_xyz: [0.0, -0.09, 0.04] # [m] tool0 -> camera_color_optical_frame
    camera_mount_rpy: [0.0, 0.0, 0.0]    # [rad] tool0 -> optical frame, R = Rz Ry Rx
    camera_calibration_file: ''          # vial_calibrate_hand_eye's file; set: replaces the two above
    tcp_offset_xyz: [0.0, 0.0, 0.15]     # [m] tool0 -> TCP (what /ur5/tcp_pose reports)
    tcp_offset_rpy: [0.0, 0.0, 0.0]      # [rad]
    hough_dp: 1.0                        # [1] inverse accumulator resolution
    hough_param1: 100.0                  # [grey levels] upper Canny threshold
    hough_param2: 12.0                   # [votes] low on purpose: over-sensitive (the paper)
    hough_blur: 5                        # [px] Gaussian pre-blur kernel
    radius_tolerance: 0.4                # [1] radius range +-40 % of the expected radius
    min_dist_fraction: 0.25              # [1] Hough min_dist / expected radius
    in_rack_threshold: 0.5               # [1] p_in_rack above which a candidate is a slot
    vacant_threshold: 0.5                # [1] p_vacant above which a slot is vacant
    dedupe_fraction: 0.5                 # [1] duplicates: centres closer than this x radius
    min_rack_slots: 3                    # in-rack slots needed to call the rack in view
    refine_centre: true                  # sub-pixel rim fit of the target's centre
    vacancy_vote: true                   # slot vacancy = vote of its duplicate candidates
    image_timeout: 2.0                   # [s wall] wait for an image newer than the request
    companion_timeout: 1.0               # [s wall] then wait for its camera_info and TCP pose
    pose_tolerance: 0.02                 # [s] |TCP pose stamp - image stamp| accepted
    threads: 1                           # torch CPU threads (the 50 ms budget is one core)
    seed: 0                              # tie-break seed
    publish_debug_image: true
    camera_trigger_service: /camera/trigger  # asked for each awaited frame when served (the
                                         # simulated camera under vial_system); '' = never
