"""The whole graph over the urscript path: ``vial_system --backend urscript`` against the
controller stand-in, one ``force`` trial to a release, every command inside the limits.

The stand-in (ur5_driver_sim/test/ur_standin) executes ur-rtde's control script on the MuJoCo
cell in real time and publishes the wrist camera as the RealSense driver would; nothing above
the bridge knows it is not a UR5. The scene has no calibration errors (hand-eye, rack height,
in-hand offset), so that the first descent takes the slot and the test stays short: what is
tested is the path, not the method (whose figures are the campaigns').
"""

import pathlib
import sys
import time

import numpy as np
import pytest
from vial_common.action_client import SafeActionClient
from vial_common.transforms import pose_from_ur_vector

from vial_msgs.action import InsertVial
from vial_msgs.srv import DetectRack

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / 'ur5_driver_sim' / 'test'))
from ur_standin.harness import standin_address, StandinProcess  # noqa: E402

from vial_insertion.system import System  # noqa: E402

pytest.importorskip('rtde_control')
pytestmark = pytest.mark.ros

EXACT_CELL = ('errors.hand_eye_translation_std=0.0', 'errors.hand_eye_rotation_std=0.0',
              'errors.rack_height_std=0.0', 'errors.pickup_offset_max=0.0')
SEED = 5
# The stand-in, the graph and the rest of `make test` share a 2-core virtual machine whose
# processes all stall at times for a few hundred ms (a real controller never pauses its 125 Hz;
# a lab PC is not this one). Two fresh-clone runs failed so with the real cell's limits: 'no
# RTDE data for 0.198 s' in a move, the stand-in's 0.5 s watchdog firing with it, and once the
# watchdog at rest. This test is about the path, so its limits tolerate a 1 s stall; those
# limits themselves are tested at their real values in test_bridge_urscript.py.
STALLING_HOST = {'ur5_bridge': {'rtde_timeout': 1.0, 'controller_watchdog_rate': 1.0,
                                'heartbeat_timeout': 1.0},
                 'force_monitor': {'silence_timeout': 1.0},
                 'rack_detector': {'pose_tolerance': 0.5}}
TRIAL_TIMEOUT = 240.0


def _bridge_limits():
    import yaml
    root = pathlib.Path(__file__).resolve().parents[2]
    with open(root / 'ur5_driver_sim' / 'config' / 'ur5_bridge_urscript.yaml') as f:
        return yaml.safe_load(f)['ur5_bridge']['ros__parameters']


@pytest.fixture(scope='module')
def standin(tmp_path_factory):
    log = tmp_path_factory.mktemp('standin') / 'standin.log'
    args = ['--camera', '--seed', str(SEED)]
    for override in EXACT_CELL:
        args += ['--set', override]
    with StandinProcess(standin_address(31), *args, log_path=log) as s:
        yield s


def wait_for_the_camera_pose(ros_client, timeout=30.0):
    """Wait until the rack detector sees an image and a TCP pose at its stamp.

    vial_system is up once every service is served, which says nothing of topics: the
    detector may not yet have matched the stand-in's camera or the bridge's poses (a first
    trial right after the start failed 'no /ur5/tcp_pose received' or 'no image received').
    A detection at the home pose does not move the arm.
    """
    client = ros_client.node.create_client(DetectRack, '/rack_detector/detect')
    ros_client.wait_for_service(client, timeout=30)
    deadline = time.monotonic() + timeout
    while True:
        response = ros_client.call(client, DetectRack.Request(refine=False), timeout=30)
        if response.success:
            return
        if time.monotonic() > deadline:
            pytest.fail(f'the detector never saw the rack: {response.message}')
        time.sleep(0.5)


def test_a_force_trial_runs_to_a_release_over_urscript(standin, ros_client, tmp_path):
    try:
        _run_trial_and_check(standin, ros_client, tmp_path)
    except BaseException:
        # What the graph and the controller said, for a failure seen only in CI.
        for log in sorted((tmp_path / 'logs').glob('*.log')) + [standin.log_path]:
            print(f'--- {log.name} (end) ---\n' + ''.join(open(log).readlines()[-30:]))
        raise


def _run_trial_and_check(standin, ros_client, tmp_path):
    with System(backend='urscript', robot_ip=standin.host, log_dir=tmp_path / 'logs',
                params=STALLING_HOST) as _:
        action = SafeActionClient(ros_client.node, InsertVial, '/insert_vial')
        ros_client.wait_for_action(action, '/insert_vial', timeout=60)
        wait_for_the_camera_pose(ros_client)
        phases = []
        goal = InsertVial.Goal(modality='force', max_attempts=3)
        handle = ros_client.wait_future(
            action.send_goal_async(goal, feedback_callback=lambda f: phases.append(
                f.feedback.phase)), 30, 'the goal response')
        assert handle.accepted
        result = ros_client.wait_future(handle.get_result_async(), TRIAL_TIMEOUT,
                                        'the force trial').result.result
    assert 'release' in phases and 'descend' in phases, phases
    # No /sim/truth on this path: the orchestrator judged by the paper's placed test.
    assert not result.judged_from_truth
    assert result.success, f'{result.failure_reason}: {result.message}'
    assert np.all(np.isfinite([result.release_position.x, result.release_position.y]))
    truth = standin.request('truth')
    assert truth['vial_state'] == 'in_slot', truth['vial_state']
    assert truth['slot_occupied'][truth['vial_slot']] is False

    # Everything the controller executed stayed inside the bridge's limits.
    limits = _bridge_limits()
    done = standin.request('commands')
    assert done['unsupported'] == []
    names = {c[1] for c in done['commands']}
    assert {'moveL', 'speedL', 'speedStop', 'setWatchdog'} <= names, names
    lo, hi = np.array(limits['workspace_min']), np.array(limits['workspace_max'])
    for _, name, args in done['commands']:
        if name == 'moveL':
            assert 0 < args['speed'] <= limits['max_tool_speed']
            assert 0 < args['acceleration'] <= limits['max_tool_acceleration']
            position = pose_from_ur_vector(args['pose'])[:3, 3]
            assert np.all(position >= lo) and np.all(position <= hi), position
        elif name == 'speedL':
            assert np.linalg.norm(args['xd'][:3]) <= 1.1 * limits['max_tool_speed']
            assert args['acceleration'] <= limits['max_tool_acceleration']
    assert truth['peak_contact_force_since_start'] < 150.0   # never a protective stop
