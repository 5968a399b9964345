# One finished insertion trial.
# The orchestrator publishes one on /insertion/trial_result for every trial that started; a
# goal refused before its trial started (a bad goal, a node of the graph missing) is answered
# with one whose header.frame_id is empty, and is not published.
std_msgs/Header header                 # stamp at release (or at abort); frame_id "base_link"
string modality                        # "visual", "force", "tactile" or "force_tactile"
bool success                           # the vial was fully inside the targeted slot at release
bool first_time_success                # success on the first descent
int32 attempts                         # descents made
float64 runtime                        # simulated seconds from home pose to release [s]
float64 peak_contact_force             # largest vial-rack contact force seen [N]

string FAILURE_NONE = ""
string FAILURE_RIM = "rim"                        # released on the rim / not in a slot
string FAILURE_WRONG_SLOT = "wrong_slot"          # inserted, but not into the targeted slot
string FAILURE_DROPPED = "dropped"                # the vial left the grasp before release
string FAILURE_SEARCH_EXHAUSTED = "search_exhausted"  # search left its bounds
string FAILURE_DETECTION = "detection_failed"     # no target found in the image
string FAILURE_TIMEOUT = "timeout"                # a step did not finish in time
string FAILURE_SAFETY_STOP = "safety_stop"        # GRIP_z fell below r_z / 2
string FAILURE_CANCELED = "canceled"              # the goal was cancelled
string FAILURE_ERROR = "error"                    # a service or the arm refused a step
string FAILURE_MISSED_RACK = "missed_rack"        # released where no rack is (no slot under it)
string failure_reason                  # one of FAILURE_* ("" on success)
string message                         # human-readable detail

geometry_msgs/Point target             # target slot centre from detection, base_link [m]
geometry_msgs/Point release_position   # TCP position at release, base_link [m]
int32 target_slot                      # true index of the targeted slot (-1 unknown)
int32 inserted_slot                    # true index of the slot the vial ended in (-1 none)
bool judged_from_truth                 # true when judged from /sim/truth, false from GRIP_z
uint32 seed                            # scene seed of the trial
