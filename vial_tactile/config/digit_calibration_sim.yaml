# The simulated DIGITs' calibration, loaded by digit_tracker in vial_system's simulated cell
# (system.SIM_TACTILE_CALIBRATION) and the launch file's default with the mujoco backend.
# Measured 2026-12-17 on the calibration jig, in the DIGIT grasp (tactile.grasp_raise 6 mm),
# the gel's shear on (gripper.fingertip_kinds.digit.shear_stiffness 20000 N/m):
#   vial_calibrate_tactile --file vial_tactile/config/digit_calibration_sim.yaml
# fit R^2 0.9998 over 7 offsets (-6..+6 mm), residuals within 0.087 mm; verification at
# -6, -3, 0, 3, 6 mm against /sim/truth: worst error 0.134 mm (bar 0.5 mm).
# DIGIT tactile-physical calibration (ordinary least squares),
# written by vial_tactile.calibration. Units: metres; positions in [0, 1].
format: vial_tactile/tactile_calibration
version: 1
model: offset_m = slope * normalized_position + intercept
slope: -0.020490407885433392
intercept: 0.010316192908700107
r_squared: 0.9998455660113716
date: '2026-12-17T07:23:18+00:00'
sensor: left
sample_count: 7
samples:
  normalized_positions: [0.7947879798569009, 0.7013538317436004, 0.599615849369918,
    0.5033157371417736, 0.4087104397349204, 0.30398995759898506, 0.21247768674314202]
  offsets_m: [-0.006, -0.004, -0.002, 0.0, 0.002, 0.004, 0.006]
  residuals_m: [-3.0663018992590704e-05, 5.483317573788844e-05, -2.9819580539897778e-05,
    -3.048159507589715e-06, 5.8450708503255885e-05, -8.731468442130068e-05, 3.75615592202172e-05]
