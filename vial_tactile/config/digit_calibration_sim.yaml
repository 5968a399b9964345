# The simulated DIGITs' calibration, loaded by digit_tracker in vial_system's simulated cell
# (system.SIM_TACTILE_CALIBRATION) and the launch file's default with the mujoco backend.
# Measured 2026-12-13 on the calibration jig, in the DIGIT grasp (tactile.grasp_raise 6 mm):
#   vial_calibrate_tactile --file vial_tactile/config/digit_calibration_sim.yaml
# fit R^2 1.0000 over 7 offsets (-6..+6 mm), residuals within 0.019 mm; verification at
# -6, -3, 0, 3, 6 mm against /sim/truth: worst error 0.148 mm (bar 0.5 mm).
# DIGIT tactile-physical calibration (ordinary least squares),
# written by vial_tactile.calibration. Units: metres; positions in [0, 1].
format: vial_tactile/tactile_calibration
version: 1
model: offset_m = slope * normalized_position + intercept
slope: -0.020372101385389793
intercept: 0.010275389787492548
r_squared: 0.9999888179223745
date: '2026-12-13T06:03:23+00:00'
sensor: left
sample_count: 7
samples:
  normalized_positions: [0.798628754692789, 0.699866172797741, 0.6034904210791209,
    0.5045996047762333, 0.4070336267691143, 0.3079880961335022, 0.20909087682926142]
  offsets_m: [-0.006, -0.004, -0.002, 0.0, 0.002, 0.004, 0.006]
  residuals_m: [-5.643827603454138e-06, -1.764515905223682e-05, 1.8978255842879224e-05,
    4.364520036497996e-06, 1.6740524310757468e-05, -1.0250675676632542e-06, -1.5769245966784813e-05]
