# Parameters of realsense_camera, the real cell's wrist camera (load with --ros-args
# --params-file <this file>). All are read at start (read-only). Set serial to the wrist
# camera's (rs-enumerate-devices, or the error the node logs, lists the connected ones);
# quoted, so that an all-digit serial stays a string.
realsense_camera:
  ros__parameters:
    serial: ''               # '' = the only RealSense connected
    width: 640               # [px] the simulated camera's size
    height: 480              # [px]
    fps: 30                  # [Hz] colour stream rate (rs-enumerate-devices lists the rates)
    publish_rate: 5.0        # [Hz] images published (the simulated camera_rate); 0 = every frame
    frame_timeout: 2.0       # [s] no frame this long = camera lost, restarted
    reconnect_period: 2.0    # [s] a missing or lost camera is opened again this often
