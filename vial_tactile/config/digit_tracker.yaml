# Default parameters of digit_tracker (load with --ros-args --params-file <this file>).
# All are read at start (read-only afterwards). In simulation also set use_sim_time: true.
digit_tracker:
  ros__parameters:
    sensors: [left, right]       # tracked DIGITs, each read from /digit/<name>/image_raw
    image_width: 320             # [px] expected frame size; any other size is a bad frame
    image_height: 240            # [px]
    reference_frames: 5          # [frames] per sensor in the reference set R (~/capture_reference)
    threshold: 0.5               # [1] the paper's t on the normalised difference image, 0..1
    min_area: 50.0               # [px^2] smaller contact regions are dropped
    min_peak_delta: 30.0         # [grey levels] peak difference from R below this = no contact
    contact_frames: 3            # [frames] in contact averaged for a neutral or a calibration sample
    deviation_threshold: 0.025   # [1] armed: stop past this |deviation_normalized| (0.5 mm of 20)
    deviation_threshold_m: 0.0   # [m] armed and calibrated: also stop past this; 0 = off
    slip_threshold: 0.01         # [1] armed: stop past this |slip_normalized| (the band end moved 4 px,
                                 # 0.25 mm: the vial sliding along its axis; beyond the paper); 0 = off
    stop_on_contact_loss: true   # armed: stop when a sensor with a neutral position loses contact
    silence_timeout: 0.1         # [s of node clock] no frame this long = SENSOR_SILENT
    backlog_grace: 0.05          # [s wall] a frame arrived this recently: not silent, whatever the
                                 # node clock says (it can run ahead of frames still in flight)
    wall_silence_timeout: 3.0    # [s wall] the same when /clock stops too; 0 = off; above the
                                 # bridge's 2 s lockstep_timeout (another monitor's hold)
    service_timeout: 5.0         # [s wall] longest wait of a service for its frames
    stop_timeout: 2.0            # [s wall] longest wait for /ur5/stop to answer
    calibration_file: ~/.ros/vial_tactile/digit_calibration.yaml   # loaded at start if present
    calibration_sensor: left     # the sensor ~/capture_calibration_sample records
    calibration_offsets: [-0.004, -0.002, 0.0, 0.002, 0.004]   # [m] ~/calibrate's default offsets
