# Hard scenario (issue 13, item 5): the reference cell with a denser target rack: the same 17
# mm holes at a 21 mm pitch with 2 mm walls (reference 25 mm, 4 mm), so a rim is a 4 mm band
# between holes, the next slot is 21 mm away, and the opened fingers (orchestrator
# gripper.release_width 22 mm) pass closer to the vials standing beside the target. A rack
# geometry the slot classifier was not trained on.
target_rack:
  pitch: 0.021
  wall: 0.002
