# The hand-eye calibration set-up: the reference cell with the ChArUco board of
# calibration_board lying on the bench in the home camera's view, at a pose drawn per reset
# that the calibration does not know (vial_calibrate_hand_eye estimates it). The target rack
# stands aside, out of the board's way (it plays no part). Everything else, the camera's
# hand-eye error included, is the reference scenario: the calibration has to find that error.
calibration_board:
  enabled: true
target_rack:
  x_range: [-0.30, -0.30]   # m; beside the robot base, clear of the board and the views
  y_range: [0.22, 0.22]
  yaw_range: [0.0, 0.0]
