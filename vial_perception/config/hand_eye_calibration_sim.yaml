# Hand-eye calibration of the wrist camera (vial_calibrate_hand_eye): tool0 -> camera_color_optical_frame,
# mount_rpy with R = Rz Ry Rx, as rack_detector's camera_mount_xyz / camera_mount_rpy.
# The simulated cell's calibration, written by `vial_calibrate_hand_eye --file <this file>`
# against `ur5_bridge` with `scenario:=hand_eye_calibration` (the reference camera and its
# hand-eye error, errors.seed 297): 0.076 mm and 0.0099 deg from the true mount, against
# 1.451 mm and 0.062 deg for the nominal one. Valid for scenarios with that camera and seed.
format: vial_perception/hand_eye_calibration
version: 1
parent_frame: tool0
child_frame: camera_color_optical_frame
mount_xyz:
- 0.0012700611228478194
- -0.08978063644523902
- 0.03921430617730445
mount_rpy:
- -0.0010060804761941758
- -0.0005163328585048274
- 0.0004904351587427711
camera:
  width: 640
  height: 480
  fx: 615.0
  fy: 615.0
  cx: 320.0
  cy: 240.0
created: '2026-12-18T19:03:51+00:00'
residuals:
  reprojection_px: 0.0635
  worst_view_px: 0.0954
  board_scatter_mm: 0.063
  board_scatter_deg: 0.02907
  views: 11
  corners: 385
method: park closed form, refined on reprojection
