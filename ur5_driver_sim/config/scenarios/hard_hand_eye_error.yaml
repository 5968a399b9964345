# Hard scenario (issue 13, item 5): the reference cell with twice its hand-eye calibration
# error: the translation and rotation std doubled, the same errors.seed, so the camera's bias
# points the same way, twice as far (about 2.6 mm instead of 1.3 mm at the rack): a cell set
# up without a careful calibration. A method tuned to the reference's bias misses here;
# a learned offset (issue 13, item 3) or the hand-eye calibration (README) takes it out.
errors:
  hand_eye_translation_std: 0.0022
  hand_eye_rotation_std: 0.0024
