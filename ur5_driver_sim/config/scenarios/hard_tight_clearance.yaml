# Hard scenario (issue 13, item 5): the reference cell with a tighter target rack: 16 mm holes
# for the 15 mm vial (0.5 mm radial clearance instead of 1 mm) and a 0.5 mm lead-in instead of
# 0.75 mm, as a machined rack for automation might be (estimate). The capture radius shrinks
# from about 1.75 mm to about 1 mm, so the same hand-eye and in-grasp errors land on the rim
# more often and a search needs finer steps. Everything else is the reference scenario.
target_rack:
  slot_diameter: 0.016
  chamfer: 0.0005
