# The tactile calibration jig (paper, "Tactile Sensor Calibration": the vial in a tight-fitting
# rack at a known place). The reference cell with its pick-up slot bored to 15.2 mm around the
# 15 mm vial: 0.1 mm radial clearance, so the vial stands where the calibration assumes it
# (in the reference's 20 mm slot it stands anywhere within 2.5 mm, and a fit would learn that).
# Used by vial_calibrate_tactile; everything else is the reference scenario.
pickup_rack:
  slot_diameter: 0.0152    # m; 0.1 mm radial clearance (a reamed hole; estimate)
errors:
  pickup_offset_max: 0.0001   # m; at most the jig's radial clearance
