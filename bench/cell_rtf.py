#!/usr/bin/env python3
"""Real-time factor of the simulated cell with every sensor streaming.

Starts ``ur5_bridge`` as fast as the host allows (``real_time_factor:=0``) with its default
sensor rates (joint states, TCP pose and wrench at 125 Hz, the wrist camera at its default
rate, /sim/truth, and with DIGIT fingertips both DIGITs at 60 Hz), keeps the arm moving back
and forth, and reports simulated seconds per wall second over a measurement window after
start-up. A figure of 1.0 or more means the cell can run in real time on this host; the
budget (DESIGN section 8) is 1.0. ``--grasp`` picks the vial first and carries it while
moving, so that DIGIT pads press on it (their depth cameras render only then).

    . tools/env.sh && python bench/cell_rtf.py --seconds 20
    . tools/env.sh && python bench/cell_rtf.py --seconds 20 --grasp \
        --extra scene.gripper.fingertips:=digit

``--breakdown`` runs the bridge's simulation loop in this process instead, without ROS (the
same cell, arm controller and sensor rates, the same moves), for ``--seconds`` simulated
seconds, and prints where its wall time goes: physics and control, the wrist camera, the
DIGITs' depth renders and their shading.
"""

import argparse
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from rclpy.qos import qos_profile_sensor_data

from geometry_msgs.msg import WrenchStamped
from sensor_msgs.msg import Image
from vial_msgs.msg import SceneTruth
from vial_msgs.srv import Gripper

from ur5_driver_sim.cell_client import CellClient, CellClientError
from ur5_driver_sim.scenario import load_scenario
from ur5_driver_sim.bridge_messages import seconds_of

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main():
    """Measure and print the real-time factor."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=20.0, help='wall seconds measured')
    parser.add_argument('--camera-rate', type=float, default=None,
                        help='override the camera rate [Hz]')
    parser.add_argument('--extra', nargs='*', default=[],
                        help='more bridge parameters as name:=value')
    parser.add_argument('--grasp', action='store_true',
                        help='pick the vial first and carry it while moving')
    parser.add_argument('--breakdown', action='store_true',
                        help='in-process, no ROS: where the simulation loop spends its time')
    args = parser.parse_args()
    if args.breakdown:
        return breakdown(args)
    os.environ.setdefault('ROS_DOMAIN_ID', str(30 + os.getpid() % 60))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    exe = ROOT / 'install' / 'ur5_driver_sim' / 'lib' / 'ur5_driver_sim' / 'ur5_bridge'
    cmd = [str(exe), '--ros-args', '-p', 'real_time_factor:=0.0']
    if args.camera_rate is not None:
        cmd += ['-p', f'camera_rate:={args.camera_rate}']
    for extra in args.extra:
        cmd += ['-p', extra]
    bridge = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                              start_new_session=True)
    client = CellClient('bench_cell_rtf')
    try:
        client.wait_ready(timeout=90)
        home = client.tcp_matrix()
        if args.grasp:
            home = pick_vial(client, home)
        stop = threading.Event()

        def keep_moving():
            k = 0
            while not stop.is_set():
                target = home.copy()
                target[:3, 3] += (0.1 * (k % 2), 0.05 * (k % 2), -0.05 * (k % 2))
                client.move(target, 0.25, 1.0)
                k += 1

        mover = threading.Thread(target=keep_moving, daemon=True)
        mover.start()
        # Each stream's sample stamps: a reader counts the samples stamped within the window
        # (it may get the last of them after the window's end) and the sample rate is that
        # count over the window's simulated seconds. Images are read reliably, as a lockstep
        # tracker and the rack detector read them.
        stamps = {}
        for topic, msg_type, qos in (('/camera/color/image_raw', Image, 2),
                                     ('/digit/left/image_raw', Image, 10),
                                     ('/digit/right/image_raw', Image, 10),
                                     ('/ur5/wrench', WrenchStamped, qos_profile_sensor_data)):
            client.node.create_subscription(
                msg_type, topic,
                lambda m, t=topic: stamps.setdefault(t, []).append(seconds_of(m.header.stamp)),
                qos)
        time.sleep(2.0)  # let the first camera frames and the move settle in
        w0, s0, c0 = time.monotonic(), client.sim_time(), cpu_seconds(bridge.pid)
        time.sleep(args.seconds)
        w1, s1, c1 = time.monotonic(), client.sim_time(), cpu_seconds(bridge.pid)
        time.sleep(1.0)  # the window's last samples still in flight
        stop.set()
        sim = s1 - s0
        rtf = sim / (w1 - w0)
        print(f'cell real-time factor: {rtf:.2f} ({sim:.1f} simulated s in {w1 - w0:.1f} wall s)')
        # CPU time of the bridge process (all its threads) per simulated second: what the
        # cell costs, less sensitive than the wall-clock figure to other load on the host.
        print(f'  ur5_bridge CPU: {(c1 - c0) / sim:.2f} s per simulated s '
              f'(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)')
        for topic in sorted(stamps):
            n = sum(1 for t in set(stamps[topic]) if s0 < t <= s1)
            print(f'  {topic}: {n} messages received = {n / sim:.1f} Hz of simulated time')
        return 0 if np.isfinite(rtf) else 1
    finally:
        client.close()
        os.killpg(bridge.pid, signal.SIGINT)
        try:
            bridge.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(bridge.pid, signal.SIGKILL)


def breakdown(args):
    """Run the bridge's loop in-process (no ROS) and print the time of each part."""
    from ur5_driver_sim import arm_controller
    from ur5_driver_sim.cell import Cell

    overrides, params = {}, {}
    for extra in args.extra:
        name, value = extra.split(':=', 1)
        if name.startswith('scene.'):
            overrides[name[len('scene.'):]] = value
        else:
            params[name] = float(value)
    scenario = load_scenario('reference', overrides)
    cell = Cell(scenario, render=True)
    cell.reset(0)
    arm = arm_controller.ArmController(cell, arm_controller.tool_transform(cell))
    camera_rate = args.camera_rate if args.camera_rate is not None else params.get(
        'camera_rate', scenario['camera']['rate'])
    digit_rate = params.get('digit_rate', 60.0) if cell.has_digits else 0.0
    parts = dict(physics_and_control=0.0, camera=0.0, truth_and_wrench=0.0)
    due = dict(camera=0.0, digit=0.0, truth=0.0)

    def tick():
        t0 = time.perf_counter()
        arm.before_step()
        cell.control_step()
        force = cell.external_wrench()[0]
        arm.after_step(force)
        t1 = time.perf_counter()
        parts['physics_and_control'] += t1 - t0
        t = cell.time
        if camera_rate > 0 and t + 1e-9 >= due['camera']:
            due['camera'] = t + 1.0 / camera_rate
            cell.render_camera()
            parts['camera'] += time.perf_counter() - t1
        if digit_rate > 0 and t + 1e-9 >= due['digit']:
            due['digit'] += 1.0 / digit_rate
            cell.render_digits()
        if t + 1e-9 >= due['truth']:
            due['truth'] = t + 1.0 / 25.0
            t2 = time.perf_counter()
            cell.truth()
            parts['truth_and_wrench'] += time.perf_counter() - t2

    def move(target, speed, acceleration):
        arm.start(target, speed, acceleration)
        while arm.busy:
            tick()

    def grip(width):
        cell.command_gripper(width, scenario['gripper']['speed_default'],
                             scenario['gripper']['force_default'])
        tick()
        while cell.gripper_state()['moving']:
            tick()

    home = cell.tcp_pose()
    if args.grasp:
        vial = scenario['vial']
        grasp = home.copy()
        grasp[:3, 3] = cell.vial_pose()[:3, 3] + (0.0, 0.0,
                                                  vial['height'] - vial['nominal_grasp_depth'])
        above = grasp.copy()
        above[2, 3] += 0.08
        move(above, 0.25, 1.2)
        move(grasp, 0.05, 0.5)
        grip(0.0)
        above[2, 3] += 0.1
        move(above, 0.1, 0.5)
        home = above
        print(f'vial grasped: {cell.truth()["vial_grasped"]}')
    for key in parts:
        parts[key] = 0.0
    stats0 = cell.digit_render_stats() if cell.has_digits else None
    w0, s0 = time.perf_counter(), cell.time
    k = 0
    while cell.time - s0 < args.seconds:
        target = home.copy()
        target[:3, 3] += (0.1 * (k % 2), 0.05 * (k % 2), -0.05 * (k % 2))
        move(target, 0.25, 1.0)
        k += 1
    wall, sim = time.perf_counter() - w0, cell.time - s0
    print(f'in-process loop: {sim / wall:.2f} x real time ({sim:.1f} simulated s in '
          f'{wall:.1f} wall s; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)')
    print('  wall ms per simulated s:')
    for key, value in parts.items():
        print(f'    {key}: {1e3 * value / sim:.0f}')
    if stats0 is not None:
        stats = cell.digit_render_stats()
        frames = stats['frames'] - stats0['frames']
        renders = stats['depth_renders'] - stats0['depth_renders']
        depth = stats['depth_seconds'] - stats0['depth_seconds']
        shading = stats['shading_seconds'] - stats0['shading_seconds']
        print(f'    digit_depth: {1e3 * depth / sim:.0f} ({renders} depth renders for '
              f'{2 * frames} sensor frames, {1e3 * depth / max(1, 2 * frames):.2f} ms a frame)')
        print(f'    digit_shading: {1e3 * shading / sim:.0f} '
              f'({1e3 * shading / max(1, 2 * frames):.2f} ms a frame)')
        print(f'    DIGIT frames: {frames / sim:.1f} Hz of simulated time per sensor')
    other = wall - sum(parts.values()) - (depth + shading if stats0 is not None else 0.0)
    print(f'    rest (moves, bookkeeping): {1e3 * other / sim:.0f}')
    cell.close()
    return 0


def cpu_seconds(pid):
    """User + system CPU seconds of a process so far (Linux /proc), all threads."""
    fields = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def pick_vial(client, home):
    """Grasp the free vial at the pick-up rack top-down and lift it; return the lifted pose."""
    vial = scenario_vial()
    at = client.reset(0).truth.vial_pose.position
    grasp = home.copy()
    grasp[:3, 3] = (at.x, at.y, at.z + vial['height'] - vial['nominal_grasp_depth'])
    above = grasp.copy()
    above[2, 3] += 0.08
    client.move(above, 0.25, 1.2)
    client.move(grasp, 0.05, 0.5)
    closed = client.gripper(Gripper.Request.COMMAND_CLOSE)
    if not closed.object_detected:
        raise CellClientError('the gripper closed on nothing')
    above[2, 3] += 0.1
    client.move(above, 0.1, 0.5)
    state = client.latest('truth', newer_than=client.sim_time()).vial_state
    if state != SceneTruth.VIAL_IN_GRASP:
        raise CellClientError('the vial is not in the grasp after the lift')
    return above


def scenario_vial():
    """The reference scenario's vial dimensions (the bench runs the reference scenario)."""
    return load_scenario('reference')['vial']


if __name__ == '__main__':
    sys.exit(main())
