"""vial_system brings the whole graph up and down: served, refused twice, no orphans, bad input.

vial_system runs as its installed executable (what `ros2 run vial_insertion vial_system`
starts), in a session of its own like a command in a terminal, and is stopped by a SIGINT to
it alone (a Ctrl-C): it must pass the stop on to every node it started. The pids it prints are
checked against /proc, while it runs (they are its children) and after it exited (nothing of
any of their process groups is left).
"""

import os
import pathlib
import re
import signal
import time

from ament_index_python.packages import get_package_prefix
import pytest

from tool_processes import processes, Tool, wait_gone
from vial_insertion.system import NODES, parse_node_params, System, SystemConflictError

pytestmark = pytest.mark.ros

UP_TIMEOUT = 90.0      # [s] a loaded 2-core host: MuJoCo, torch and six Python processes
STOP_TIMEOUT = 30.0    # [s] vial_system's own stop escalates to SIGKILL after 15 s
VIAL_SYSTEM = pathlib.Path(get_package_prefix('vial_insertion'), 'lib', 'vial_insertion',
                           'vial_system')


def start_vial_system(*args, log_dir):
    """vial_system as a subprocess (tool_processes.Tool)."""
    return Tool([VIAL_SYSTEM, '--log-dir', log_dir, *args], 'vial_system')


def test_bad_scenario_key_reports_the_bridge_exit(tmp_path):
    # The bridge refuses the key at start; vial_system must say so and stop the rest, not
    # wait out its timeout for services that will never come.
    vs = start_vial_system('--set', 'target_rack.colour=red', log_dir=tmp_path)
    try:
        code = vs.wait(STOP_TIMEOUT + 30.0)
        out = vs.output
        assert code == 1, out
        assert 'cannot start: ur5_bridge exited with code 2' in out, out
        assert 'target_rack.colour: unknown key' in out, out
        pids = vs.node_pids()
        assert set(pids) == set(NODES) - {'digit_tracker'}, out
        assert wait_gone(pids.values()) == [], out
    finally:
        vs.kill()


def test_system_up_refuses_a_second_and_stops_without_orphans(tmp_path, ros_client):
    vs = start_vial_system(log_dir=tmp_path / 'first')
    try:
        vs.wait_line('system up', UP_TIMEOUT)
        pids = vs.node_pids()
        # Rubber fingertips (the default): every node but the tracker, each a child of
        # vial_system in a process group of its own.
        assert set(pids) == set(NODES) - {'digit_tracker'}, vs.output
        children = {pid for pid, ppid, _, _ in processes() if ppid == vs.proc.pid}
        assert children == set(pids.values()), vs.output
        assert all(os.getpgid(pid) == pid for pid in pids.values())

        # The graph as another client sees it: the orchestrator's interfaces are served.
        node = ros_client.node
        deadline = time.monotonic() + 10.0
        while not (node.count_services('/trigger_insertion')
                   and node.count_services('/insert_vial/_action/send_goal')):
            assert time.monotonic() < deadline, 'orchestrator not visible in the graph'
            time.sleep(0.1)

        # A second system on the same domain is refused before it starts anything.
        second = System(log_dir=tmp_path / 'second', discovery_wait=5.0)
        with pytest.raises(SystemConflictError, match='already up on ROS domain') as refused:
            second.start(timeout=10.0)
        # What discovery showed first may be any part of the first system: all are named.
        message = str(refused.value)
        parts = ['/clock']
        for name, spec in NODES.items():
            if name != 'digit_tracker':
                parts += [name, *spec.services, *spec.actions]
        assert any(part in message for part in parts), message
        assert second.processes == {} and second.log_dir is None
        assert vs.proc.poll() is None, vs.output

        # Ctrl-C: every node stops by its own SIGINT handling (exit 0, not SIGKILL).
        os.kill(vs.proc.pid, signal.SIGINT)
        assert vs.wait(STOP_TIMEOUT) == 0, vs.output
        stopped = re.search(r'stopped: (.*)', vs.output)
        assert stopped, vs.output
        assert stopped.group(1) == ', '.join(f'{name} exit 0' for name in pids), vs.output
        assert wait_gone(pids.values()) == [], vs.output
    finally:
        vs.kill()


def test_the_simulated_digit_tracker_loads_the_shipped_calibration():
    command = System(fingertips='digit').command('digit_tracker')
    (value,) = [a for a in command if a.startswith('calibration_file:=')]
    path = pathlib.Path(value.split(':=', 1)[1])
    assert path.name == 'digit_calibration_sim.yaml' and path.is_file()
    # A file of one's own is the tracker's instead (vial_calibrate_tactile names its own).
    command = System(fingertips='digit', params={
        'digit_tracker': {'calibration_file': '/tmp/mine.yaml'}}).command('digit_tracker')
    assert [a for a in command if a.startswith('calibration_file:=')] == \
        ['calibration_file:=/tmp/mine.yaml']


def test_the_urscript_system_runs_the_real_cell_parameters():
    system = System(backend='urscript', robot_ip='192.168.56.101')
    bridge = system.command('ur5_bridge')
    assert bridge[bridge.index('--params-file') + 1].endswith('ur5_bridge_urscript.yaml')
    assert '-p' in bridge and 'robot_ip:=192.168.56.101' in bridge
    assert 'backend:=urscript' in bridge
    assert not any(a.startswith(('scenario:=', 'seed:=', 'scene.')) for a in bridge)
    assert not system.use_sim_time and not any('use_sim_time' in a for a in bridge)
    assert 'use_truth:=false' in system.command('orchestrator')
    assert '/sim/reset' not in system.interfaces()[0]


@pytest.mark.parametrize('kwargs, named', [
    (dict(backend='urscript'), 'robot_ip'),
    (dict(backend='urscript', robot_ip='10.0.0.2', overrides={'target_rack.rows': 3}),
     'overrides'),
    (dict(backend='urscript', robot_ip='10.0.0.2', seed=4), 'seed'),
    (dict(backend='urscript', robot_ip='10.0.0.2', real_time_factor=0.0), 'real_time_factor'),
    (dict(robot_ip='10.0.0.2'), 'robot_ip'),
])
def test_options_of_the_other_backend_are_refused(kwargs, named):
    with pytest.raises(ValueError, match=named):
        System(**kwargs)


def test_node_parameters_are_parsed_per_node_and_a_bad_one_is_named():
    # vial_system, vial_trials and vial_campaign take --param the same way.
    assert parse_node_params(['rack_detector:camera_calibration_file=/cell/he.yaml',
                              'rack_detector:threads=2', 'force_monitor:ratio=0.3']) == {
        'rack_detector': {'camera_calibration_file': '/cell/he.yaml', 'threads': '2'},
        'force_monitor': {'ratio': '0.3'}}
    for text, match in (('threads=2', 'expects NODE:NAME=VALUE'),
                        (':threads=2', 'expects NODE:NAME=VALUE'),
                        ('rack_detectr:threads=2', "no node 'rack_detectr'"),
                        ('rack_detector:threads', 'expects KEY=VALUE')):
        with pytest.raises(ValueError, match=match):
            parse_node_params([text])


def test_the_simulated_cells_nodes_take_its_nominal_geometry_from_the_scenario():
    # A camera tilted 15 degrees and a higher rack: the detector and the orchestrator are told
    # (the campaign that released every vial beside the rack was told neither); the errors
    # the scenario draws are never passed.
    system = System(overrides={'camera.mount_rpy': '[0.0, 0.2618, 0.0]',
                               'target_rack.height': '0.025',
                               'errors.hand_eye_translation_std': '0.002'})
    detector = system.command('rack_detector')
    for value in ('camera_mount_rpy:=[0.0, 0.2618, 0.0]', 'camera_mount_xyz:=[0.0, -0.09, 0.04]',
                  'tcp_offset_xyz:=[0.0, 0.0, 0.15]', 'rack_height:=0.025',
                  'slot_diameter:=0.017', 'slot_pitch:=0.025'):
        assert value in detector, (value, detector)
    orchestrator = system.command('orchestrator')
    assert 'rack.height:=0.025' in orchestrator
    assert 'visual.camera_offset:=[0.0, -0.09, -0.11]' in orchestrator
    assert not any('hand_eye' in v or 'errors' in v for v in detector + orchestrator)
    # A parameter that says the same is taken; one that contradicts the scenario is refused.
    agreeing = System(params={'rack_detector': {'rack_height': '0.020'}})
    assert 'rack_height:=0.020' in agreeing.command('rack_detector')
    with pytest.raises(ValueError, match='rack_detector:rack_height=0.03 contradicts the '
                                         'scenario, which puts it at 0.02'):
        System(params={'rack_detector': {'rack_height': '0.03'}})
    with pytest.raises(ValueError, match='camera_mount_rpy=.* contradicts'):
        System(overrides={'camera.mount_rpy': '[0.0, 0.2618, 0.0]'},
               params={'rack_detector': {'camera_mount_rpy': '[0.0, 0.0, 0.0]'}})
    # A real cell has no scenario: its parameter files are the description.
    assert System(backend='urscript', robot_ip='127.0.0.1').geometry == {}
