"""ros_port's pure parts: pose conversions (round trips, bad poses refused), in-hand position."""

import numpy as np
import pytest

from geometry_msgs.msg import Pose
from vial_msgs.msg import TactileContact

from vial_insertion import ros_port, workflow


def test_pose_round_trip_keeps_the_top_down_grasp():
    R = workflow.quaternion_matrix(workflow.TOP_DOWN)
    T = workflow.pose_matrix((-0.5, -0.1, 0.09), R)
    back = ros_port.matrix_of(ros_port.pose_of(T))
    assert np.allclose(back, T, atol=1e-12)


@pytest.mark.parametrize('bad', ['nan_position', 'zero_quaternion'])
def test_a_bad_pose_from_the_graph_is_a_port_error(bad):
    pose = Pose()
    if bad == 'nan_position':
        pose.position.x = float('nan')
    else:
        pose.orientation.w = 0.0
    with pytest.raises(workflow.PortError, match='not a valid pose'):
        ros_port.matrix_of(pose, '/ur5/tcp_pose')


def _contact(sensor, position=0.0, calibrated=True, in_contact=True, status=0, message=''):
    return TactileContact(sensor=sensor, position=position, calibrated=calibrated,
                          in_contact=in_contact, status=status, message=message)


def test_the_in_hand_position_is_the_mean_of_the_first_calibrated_contacts():
    # The right sensor has no calibration (the tracker fits the left one): it is skipped.
    contacts = [_contact('right', 9.0, calibrated=False), _contact('left', 0.001),
                _contact('left', float('nan')), _contact('left', 0.002),
                _contact('right', 9.0, calibrated=False), _contact('left', 0.006),
                _contact('left', 0.100)]
    assert ros_port.in_hand_position(contacts, 3) == pytest.approx(0.003)
    assert ros_port.in_hand_position(contacts[:4], 3) is None     # not enough yet: wait


def test_no_usable_contact_is_a_port_error_naming_each_sensor_reason():
    contacts = [_contact('left', in_contact=False), _contact('right', calibrated=False)] * 6
    with pytest.raises(workflow.PortError) as error:
        ros_port.in_hand_position(contacts, 3)
    assert 'left: no contact' in str(error.value)
    assert 'right: not calibrated (run vial_calibrate_tactile' in str(error.value)
    silent = [_contact('left', status=TactileContact.STATUS_SENSOR_SILENT,
                       message='left went silent')] * 12
    with pytest.raises(workflow.PortError, match='left: left went silent'):
        ros_port.in_hand_position(silent, 3)
    assert ros_port.in_hand_position(contacts[:11], 3) is None    # 11 < 4 x 3: keep waiting


def _truth(seed, stamp):
    from vial_msgs.msg import SceneTruth
    msg = SceneTruth(seed=seed)
    msg.header.stamp.sec = int(stamp)
    msg.header.stamp.nanosec = int(round((stamp - int(stamp)) * 1e9))
    return msg


def test_a_truth_from_before_the_trials_scene_is_never_taken():
    # The reset to seed 1001 was answered at t = 50.0; this node's clock lags at 49.9, and the
    # newest truth it holds is the previous scene's at 49.96: no older than its clock.
    stale, fresh = _truth(1000, 49.96), _truth(1001, 50.02)
    assert ros_port.truth_of_scene(stale, 49.9, None)             # the old rule took it
    scene = (1001, 50.0)                                          # /sim/scene's answer
    assert not ros_port.truth_of_scene(stale, 49.9, scene)        # wait for a newer one
    assert ros_port.truth_of_scene(fresh, 49.9, scene)
    assert not ros_port.truth_of_scene(fresh, 50.1, scene)        # older than the call
    # The same seed reset again under the trial cannot be told apart; another seed can.
    with pytest.raises(workflow.PortError, match='seed 1002.*seed 1001.*reset under the trial'):
        ros_port.truth_of_scene(_truth(1002, 60.0), 55.0, scene)
