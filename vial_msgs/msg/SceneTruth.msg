# Ground truth of the simulated cell (simulation only).
std_msgs/Header header                  # stamp of the simulation step; frame_id base_link
uint32 seed                             # seed of the last /sim/reset

geometry_msgs/Pose rack_pose            # target rack frame (centre of its top face) [m]
int32 rows                              # slot rows of the target rack
int32 columns                           # slot columns of the target rack
float64 pitch                           # centre-to-centre slot distance [m]
float64 slot_diameter                   # hole diameter [m]
float64 rack_height                     # true height of the rack's top face above the bench [m]
geometry_msgs/Point[] slot_centres      # slot centres on the top face, row-major [m]
bool[] slot_occupied                    # occupancy, same order as slot_centres

uint8 VIAL_AT_PICKUP = 0                # resting in the pick-up rack
uint8 VIAL_IN_GRASP = 1                 # held between the fingers
uint8 VIAL_IN_SLOT = 2                  # fully inside a slot: seated, or held upright 5+ mm deep
uint8 VIAL_PARTIAL = 3                  # partly inside a slot (jammed)
uint8 VIAL_ON_RACK = 4                  # resting on the rack's top (rim)
uint8 VIAL_FALLEN = 5                   # anywhere else (bench, tipped over)
uint8 vial_state                        # one of VIAL_*
int32 vial_slot                         # index of the slot the vial is in or over, -1 none
geometry_msgs/Pose vial_pose            # vial frame (centre of its bottom face) [m]
float64 vial_grasp_offset               # vial axis offset along the pad from the pad centre [m]
float64 vial_tilt                       # angle of the vial axis from vertical [rad]

float64 contact_force                   # vial-rack contact force magnitude now [N]
float64 peak_contact_force              # largest vial-rack contact force since reset [N]
geometry_msgs/Pose camera_pose          # true wrist-camera optical frame pose [m]
geometry_msgs/Vector3 hand_eye_error    # true minus nominal camera position [m]
geometry_msgs/Pose camera_mount         # true tool0 -> camera optical frame (hand-eye truth) [m]
float64 rack_height_error               # true minus nominal rack height [m]
