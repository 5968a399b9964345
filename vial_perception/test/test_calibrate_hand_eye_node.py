"""vial_calibrate_hand_eye in the simulated cell: the arm calibrates the camera, the truth checks.

The installed tool runs against the installed ``ur5_bridge`` with the scenario
``hand_eye_calibration`` (the reference camera and its hand-eye error, a board on the bench at
a pose drawn from the reset seed) at real-time factor 0. About 20 s.
"""

import pathlib
import shutil
import subprocess
import time

import numpy as np
import pytest
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import PoseStamped

from vial_perception import hand_eye

pytestmark = pytest.mark.ros

CONFIG = pathlib.Path(__file__).resolve().parents[1] / 'config'


def _true_mount():
    from ur5_driver_sim.cell import Cell
    from ur5_driver_sim.scenario import load_scenario
    return Cell(load_scenario('hand_eye_calibration'), render=False).truth()['camera_mount']


def _run(*args, timeout=240):
    from ament_index_python.packages import get_package_prefix
    exe = f"{get_package_prefix('vial_perception')}/lib/vial_perception/vial_calibrate_hand_eye"
    done = subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout)
    return done.returncode, done.stdout + done.stderr


def test_the_arm_calibrates_the_camera_within_the_bar_and_a_refusal_writes_nothing(
        nodes, ros_client, tmp_path):
    bridge = nodes.start('ur5_driver_sim', 'ur5_bridge',
                         params={'scenario': 'hand_eye_calibration', 'real_time_factor': 0.0})
    poses = []
    ros_client.node.create_subscription(
        PoseStamped, '/ur5/tcp_pose', poses.append,
        QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE))
    deadline = time.monotonic() + 60
    while not poses:
        assert time.monotonic() < deadline and bridge.poll() is None, nodes.output(bridge)
        time.sleep(0.05)
    path = tmp_path / 'hand_eye.yaml'
    shutil.copy(CONFIG / 'hand_eye_calibration_sim.yaml', path)     # a good calibration
    before = path.read_bytes()

    # Another board than the one on the bench: not in view, nothing moves, nothing written.
    other = tmp_path / 'board.yaml'
    other.write_text('squares: [8, 6]\nsquare_length: 0.028\nmarker_length: 0.021\n'
                     'dictionary: DICT_4X4_50\n')
    start = poses[-1].pose.position
    code, out = _run('--file', str(path), '--board', str(other))
    assert code == 1, out
    assert 'from the start pose: board not in view' in out and 'nothing was moved' in out
    assert path.read_bytes() == before
    now = poses[-1].pose.position
    assert np.allclose((now.x, now.y, now.z), (start.x, start.y, start.z), atol=1e-4)

    # The calibration itself: written, verified against /sim/truth by the tool.
    code, out = _run('--file', str(path))
    assert code == 0, out
    assert 'verified' in out and 'NOT verified' not in out
    for name in ('tsai', 'park', 'horaud', 'daniilidis'):
        assert f'  {name}' in out
    X, data = hand_eye.load_calibration(path)
    dt, dr = hand_eye.mount_error(X, _true_mount())
    assert dt < 0.3e-3 and np.degrees(dr) < 0.05, out      # measured 0.076 mm, 0.0099 deg
    assert data['residuals']['views'] >= hand_eye.MIN_VIEWS
    assert data['residuals']['reprojection_px'] < hand_eye.MAX_REPROJECTION_PX
    # The arm is back where it started.
    now = poses[-1].pose.position
    assert np.allclose((now.x, now.y, now.z), (start.x, start.y, start.z), atol=1e-3)
    assert bridge.poll() is None, nodes.output(bridge)
