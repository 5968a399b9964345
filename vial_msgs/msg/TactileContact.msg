# One processed DIGIT frame (or a sensor fault) from digit_tracker.
std_msgs/Header header            # stamp of the tactile frame this was computed from

uint8 STATUS_OK = 0               # a frame was processed
uint8 STATUS_NO_REFERENCE = 1     # no reference set R yet: nothing can be tracked
uint8 STATUS_SENSOR_SILENT = 2    # no frame for longer than the silence timeout
uint8 STATUS_BAD_FRAME = 3        # a frame of the wrong size or encoding was refused
uint8 status                      # one of STATUS_*
string message                    # human-readable detail of the status

string sensor                     # which sensor: "left", "right"
bool in_contact                   # a contact region larger than the minimum area was found
float64 position_normalized       # contact centroid across the sensor, [0, 1] (0 = left edge)
float64 position                  # contact position on the pad through the calibration [m]
bool calibrated                   # true when position comes from a fitted calibration
bool neutral_set                  # true once the neutral position after the grasp is taken
float64 deviation_normalized      # position_normalized minus the neutral position [1]
float64 deviation                 # position minus the neutral position [m]
# BEYOND THE PAPER: how far the contact's ends inside the image (the vial's top edge in the
# DIGIT grasp) moved along the sensor's vertical since the neutral position: a vial sliding
# along its own axis in the grasp. In the units of deviation_normalized (pixels over the
# image width less one; positive down the image); NaN when no end of the neutral contact lay
# inside the image, or as deviation_normalized.
float64 slip_normalized
float64 slip                      # slip_normalized through the calibration's slope [m]
float64 area                      # area of the largest contact region [px^2]
int32 region_count                # number of contact regions kept after the area filter
float64 tilt                      # principal-axis angle of the largest region from vertical [rad]
