# The ChArUco board vial_calibrate_hand_eye looks for (OpenCV cv2.aruco.CharucoBoard).
# This is the board of the simulated cell (ur5_driver_sim scenario key calibration_board):
# 8 x 6 squares of 28 mm with 21 mm DICT_5X5_100 markers, 224 x 168 mm, printed on A4.
# For a printed board, measure it and write what you measured (README, "Hand-eye
# calibration"): the calibration's translation scales with square_length.
squares: [8, 6]           # squares along the board's long side, then its short side
square_length: 0.028      # [m] one chessboard square, as measured on the print
marker_length: 0.021      # [m] the ArUco marker inside a white square, as measured
dictionary: DICT_5X5_100  # cv2.aruco predefined dictionary the board was generated with
