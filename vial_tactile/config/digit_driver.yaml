# Parameters of the two digit_driver nodes of the real cell, one per DIGIT. Run each with its
# node name so that it reads its section:
#   digit_driver --ros-args -r __node:=digit_driver_left --params-file <this file>
#   digit_driver --ros-args -r __node:=digit_driver_right --params-file <this file>
# Set each serial to the DIGIT on that finger (printed on the sensor, or listed in the error
# the node logs when its serial is not connected). All are read at start (read-only).
# Everything else is the node's default.
digit_driver_left:
  ros__parameters:
    side: left               # publishes /digit/left/image_raw, frame_id digit_left
    serial: ''               # e.g. D20001; '' = the only DIGIT connected
    rate: 60.0               # [Hz] 60 or 30 at QVGA (30 or 15 at VGA)
    resolution: QVGA         # 320 x 240, the simulated cell's size (VGA: 640 x 480)
    intensity: 15            # [0..15] LED level
    rotate_180: false        # turn the frames by 180 degrees (sensor mounted upside down)
    reconnect_period: 2.0    # [s] a missing or lost sensor is opened again this often
digit_driver_right:
  ros__parameters:
    side: right              # publishes /digit/right/image_raw, frame_id digit_right
    serial: ''
    rate: 60.0
    resolution: QVGA
    intensity: 15
    rotate_180: false
    reconnect_period: 2.0
