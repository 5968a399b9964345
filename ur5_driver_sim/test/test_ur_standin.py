"""The controller stand-in against the pinned ur-rtde: the script it uploads, what it executes.

The stand-in implements the command ids of ``rtde_control``, the script ``ur-rtde`` 1.6.5
uploads. An upgrade that renumbers a command must fail here, not on a robot: the first test
takes the script the client really uploads and checks each id the stand-in implements against
the URScript that branch runs.
"""

import re
import time

import pytest

from ur_standin import controller
from ur_standin.harness import standin_address, StandinProcess

rtde_control = pytest.importorskip('rtde_control')
rtde_receive = pytest.importorskip('rtde_receive')

# What each implemented branch of the uploaded script must do (a URScript call in its body).
BRANCH_MARKERS = {
    controller.CMD_MOVEL: 'movel(pose, a=acceleration, v=velocity)',
    controller.CMD_FORCE_MODE: 'global force_thrd = run force_thread()',
    controller.CMD_FORCE_MODE_STOP: 'end_force_mode()',
    controller.CMD_ZERO_FT: 'zero_ftsensor()',
    controller.CMD_SPEEDL: 'speed_type = 0',
    controller.CMD_SPEED_STOP: 'kill speed_thrd',
    controller.CMD_SET_PAYLOAD: 'set_payload(mass, cog)',
    controller.CMD_STOPL: 'exec_stopl_stopj(cmd, "stopl',
    controller.CMD_STOPJ: 'exec_stopl_stopj(cmd, "stopj',
    controller.CMD_SET_WATCHDOG: 'rtde_set_watchdog("input_int_register_0"',
    controller.CMD_IS_STEADY: 'is_steady()',
    controller.CMD_STOP_SCRIPT: 'Received stop script',
}


def branches(script):
    """{command id: the text of its branch} of the script's process_cmd."""
    out = {}
    matches = list(re.finditer(r'^\s*(?:el)?if cmd == (\d+):.*$', script, re.MULTILINE))
    for k, m in enumerate(matches):
        end = matches[k + 1].start() if k + 1 < len(matches) else len(script)
        out.setdefault(int(m.group(1)), script[m.end():end])
    return out


@pytest.fixture(scope='module')
def standin(tmp_path_factory):
    log = tmp_path_factory.mktemp('standin') / 'standin.log'
    with StandinProcess(standin_address(21), log_path=log) as s:
        yield s


@pytest.fixture(scope='module')
def clients(standin):
    control = rtde_control.RTDEControlInterface(standin.host)
    receive = rtde_receive.RTDEReceiveInterface(
        standin.host, -1.0, ['timestamp', 'actual_q', 'actual_TCP_pose', 'robot_mode',
                             'safety_mode', 'runtime_state'])
    yield control, receive
    control.stopScript()
    control.disconnect()
    receive.disconnect()


def test_the_uploaded_script_uses_the_command_ids_the_standin_implements(standin, clients):
    programs = standin.request('programs')['programs']
    assert programs, 'ur-rtde uploaded no program'
    script = programs[-1]
    assert script.startswith('def rtde_control():')
    found = branches(script)
    for cmd, marker in BRANCH_MARKERS.items():
        assert cmd in found, f'the uploaded script has no branch for command {cmd}'
        assert marker in found[cmd], (
            f'command {cmd} ({controller.IMPLEMENTED[cmd]}) no longer does {marker!r}: '
            'ur-rtde changed its protocol; update the stand-in')
    realtime = re.search(r'if (cmd == \d+(?: or cmd == \d+)*):\n\s*# for realtime', script)
    assert realtime, 'the main loop no longer lists its realtime commands'
    ids = {int(v) for v in re.findall(r'cmd == (\d+)', realtime.group(1))}
    assert ids == controller.REALTIME_COMMANDS
    # Registers from 0 (FLAG_UPPER_RANGE_REGISTERS, which the bridge does not set, shifts them)
    assert 'global reg_offset_float = 0' in script.replace('# float register offset\n', '')


def test_a_movel_and_a_speed_move_run_on_the_cell_and_are_recorded(standin, clients):
    control, receive = clients
    start = receive.getActualTCPPose()
    assert receive.getRobotMode() == controller.ROBOT_MODE_RUNNING
    goal = list(start)
    goal[2] -= 0.03
    assert control.moveL(goal, 0.1, 0.5)
    reached = receive.getActualTCPPose()
    assert abs(reached[2] - goal[2]) < 0.0005 and abs(reached[0] - goal[0]) < 0.0005
    control.speedL([0.0, 0.0, 0.02, 0.0, 0.0, 0.0], 0.5, 0.0)
    time.sleep(0.5)
    control.speedStop(2.0)
    risen = receive.getActualTCPPose()[2] - reached[2]
    assert 0.004 < risen < 0.012          # about 0.02 m/s for 0.5 s, less the ramps
    assert control.isSteady()
    done = standin.request('commands')
    names = [c[1] for c in done['commands']]
    assert names[-3:] == ['moveL', 'speedL', 'speedStop']
    movel = [c for c in done['commands'] if c[1] == 'moveL'][-1][2]
    assert movel['speed'] == pytest.approx(0.1) and movel['acceleration'] == pytest.approx(0.5)
    assert done['unsupported'] == []


def test_force_mode_pushes_down_at_its_speed_limit_until_force_mode_stop(standin, clients):
    # In free air the controller's force mode moves along the set force at the limit of the
    # compliant axis (the stand-in runs the mujoco backend's law): at most 4 mm/s down for 1 s
    # of wall time (less on a loaded host, where the stand-in's 125 Hz loop runs behind: 2.43
    # mm measured beside a make test); forceModeStop holds the arm there.
    control, receive = clients
    assert control.zeroFtSensor()
    time.sleep(0.1)
    z0 = receive.getActualTCPPose()[2]
    # Zeroed on one sample, the reading has up to several newtons of error: pushing with 20 N
    # takes that out of the question here.
    assert control.forceMode([0.0] * 6, [1, 1, 1, 0, 0, 0], [0.0, 0.0, -20.0, 0.0, 0.0, 0.0],
                             2, [0.004, 0.004, 0.004, 0.05, 0.05, 0.05])
    time.sleep(1.0)
    assert control.forceModeStop()
    time.sleep(0.2)
    z1 = receive.getActualTCPPose()[2]
    assert 0.001 < z0 - z1 < 0.0041, z0 - z1
    time.sleep(0.3)
    assert receive.getActualTCPPose()[2] == pytest.approx(z1, abs=1e-4)
    done = standin.request('commands')
    names = [c[1] for c in done['commands']]
    assert names[-3:] == ['zeroFtSensor', 'forceMode', 'forceModeStop'], names[-4:]
    args = [c for c in done['commands'] if c[1] == 'forceMode'][-1][2]
    assert args['selection'] == [1, 1, 1, 0, 0, 0] and args['wrench'][2] == -20.0
    assert done['unsupported'] == []
