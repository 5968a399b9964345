"""Stop latency of a guarded descent: /ur5/stop (or a silent monitor) to the arm at rest.

Measured on the two paths of the bridge, in wall time on this machine:

- ``urscript``: ur5_bridge (urscript backend) against the controller stand-in
  (ur5_driver_sim/test/ur_standin) over loopback: the stop is ``speedStop`` over ur-rtde, the
  arm at rest when the bridge sees the TCP below 1 mm/s in the RTDE stream and ends the goal;
- ``mujoco``: ur5_bridge (mujoco backend, real-time factor 1, lockstep off so that no monitor
  need acknowledge samples): the stop decelerates the simulated arm, the goal ends at rest.

Each trial: a guarded descent at ``--speed``, the stop ``--after`` seconds in, the time from
the stop request leaving this process to the MoveLinear result arriving (the goal ends only
once the arm is at rest on both paths). With ``--silence`` (urscript only) the stop is not
requested: this process stops sending the monitor's heartbeats, and the figure is from the
last heartbeat to the result (the bridge's ``heartbeat_timeout`` plus the stop).

With ``--contact`` (urscript only) the real ``force_monitor`` runs and stops the arm: the
empty gripper descends at the force method's 20 mm/s (acceleration 0.1 m/s^2) onto the bench,
and the figure is from the first 8 ms tick of the stand-in whose true contact force exceeds
1 N (its wall clock, the same host's) to the result: the paper's force stop (a 1 s FIFO, the
20 % rule) plus the stop. The mujoco path would need the arm's true contact force, which its
/sim/truth does not carry.

With ``--trial`` (both paths) the whole graph runs ``force`` trials (``vial_system``, the
shipped parameters; the reference scenario, one scene a seed of ``--seeds``) and every
descent is a figure: the held vial meets the rack (a rim, a neighbour, or the slot's floor),
``force_monitor`` stops it. The instants come from the physics of each path, through
``ur5_driver_sim.contact_log``: the contact's onset (true force over 1 N), the stop reaching
the motion (``speedStop`` executed by the controller; ``/ur5/stop`` received by the mujoco
bridge) and the arm at rest (motion ended, TCP under 1 mm/s). Over urscript in wall time (the
stand-in's clock, the same host's); in the mujoco cell in simulated time at real-time factor 1
with lockstep on, as ``vial_system`` runs it (the monitor holds simulated time until it has
judged each sample: the figure does not depend on the host), with the wall time beside it.

    . tools/env.sh && python bench/stop_latency.py --backend urscript --trials 10
    . tools/env.sh && python bench/stop_latency.py --backend urscript --trials 10 --silence
    . tools/env.sh && python bench/stop_latency.py --backend mujoco --trials 10
    . tools/env.sh && python bench/stop_latency.py --backend urscript --trials 10 --contact
    . tools/env.sh && python bench/stop_latency.py --backend urscript --trial --seeds 1-6
    . tools/env.sh && python bench/stop_latency.py --backend mujoco --trial --seeds 1-6
"""

import argparse
import copy
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import threading
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / 'ur5_driver_sim' / 'test')]

os.environ.setdefault('ROS_DOMAIN_ID', '88')
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import rclpy  # noqa: E402
from rclpy.qos import QoSProfile, QoSReliabilityPolicy  # noqa: E402

from geometry_msgs.msg import PoseStamped  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402
from ur_standin.harness import StandinProcess  # noqa: E402
from vial_common.action_client import SafeActionClient  # noqa: E402
from vial_common.executors import QueueAwareExecutor  # noqa: E402
from ur5_driver_sim.contact_log import latencies as contact_latencies  # noqa: E402
from vial_insertion.system import System  # noqa: E402
from vial_msgs.action import InsertVial, MoveLinear  # noqa: E402
from vial_msgs.msg import MonitorHeartbeat  # noqa: E402
from vial_msgs.srv import DetectRack  # noqa: E402

BRIDGE = ROOT / 'install' / 'ur5_driver_sim' / 'lib' / 'ur5_driver_sim' / 'ur5_bridge'
CONFIG = ROOT / 'install' / 'ur5_driver_sim' / 'share' / 'ur5_driver_sim' / 'config'
MONITOR = ROOT / 'install' / 'vial_insertion' / 'lib' / 'vial_insertion' / 'force_monitor'
MONITOR_CONFIG = (ROOT / 'install' / 'vial_insertion' / 'share' / 'vial_insertion' / 'config' /
                  'force_monitor.yaml')
CONTACT_SPEED = 0.02     # [m/s] the orchestrator's motion.descent_speed
# [N] a descent whose peak true force passed this met the rim, a neighbour or the slot's floor
# squarely; below, the vial grazed a slot's wall on its way down first and the onset is that
# graze's (the monitor's 20 % rule fires only on the harder contact that follows).
HARD_CONTACT = 50.0
BENCH_ABOVE = 0.04       # [m] TCP height the contact descents start from (pads 10 mm lower)


def wait(future, timeout, what):
    deadline = time.monotonic() + timeout
    while not future.done():
        if time.monotonic() > deadline:
            raise RuntimeError(f'{what} did not finish in {timeout} s')
        time.sleep(0.0005)
    return future.result()


class Client:
    def __init__(self):
        rclpy.init()
        self.node = rclpy.create_node('stop_latency_bench')
        self.executor = QueueAwareExecutor(num_threads=4)
        self.executor.add_node(self.node)
        threading.Thread(target=self.executor.spin, daemon=True).start()
        self.tcp = None
        self.node.create_subscription(
            PoseStamped, '/ur5/tcp_pose', lambda m: setattr(self, 'tcp', m.pose),
            QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE))
        self.move = SafeActionClient(self.node, MoveLinear, '/ur5/move_linear')
        self.stop = self.node.create_client(Trigger, '/ur5/stop')
        self.arm_monitor = self.node.create_client(SetBool, '/force_monitor/arm')
        self.beats = self.node.create_publisher(MonitorHeartbeat, '/monitors/heartbeat',
                                                QoSProfile(depth=100))
        self.beating = False
        threading.Thread(target=self._beat, daemon=True).start()

    def _beat(self):
        while True:
            if self.beating:
                msg = MonitorHeartbeat(monitor='bench', topic='/ur5/wrench', armed=True)
                msg.header.stamp = self.node.get_clock().now().to_msg()
                self.beats.publish(msg)
                self.last_beat = time.monotonic()
            time.sleep(0.008)

    def goal(self, dz, speed, guarded, dx=0.0, dy=0.0, acceleration=0.5):
        target = copy.deepcopy(self.tcp)
        target.position.x += dx
        target.position.y += dy
        target.position.z += dz
        handle = wait(self.move.send_goal_async(MoveLinear.Goal(
            target=target, speed=speed, acceleration=acceleration, guarded=guarded)), 20,
            'goal')
        if not handle.accepted:
            raise RuntimeError('goal rejected')
        return handle

    def close(self):
        self.executor.shutdown(timeout_sec=5)
        self.node.destroy_node()
        rclpy.try_shutdown()


def run(args):
    if args.trial:
        return run_trials(args)
    logs = pathlib.Path(tempfile.mkdtemp(prefix='stop_latency_'))
    standin = None
    if args.backend == 'urscript':
        standin = StandinProcess('127.0.0.44', log_path=logs / 'standin.log').start()
        cmd = [str(BRIDGE), '--ros-args', '--params-file',
               str(CONFIG / 'ur5_bridge_urscript.yaml'), '-p', f'robot_ip:={standin.host}']
    else:
        cmd = [str(BRIDGE), '--ros-args', '--params-file', str(CONFIG / 'ur5_bridge.yaml'),
               '-p', 'lockstep:=false', '-p', 'camera_rate:=0.0']
    bridge = subprocess.Popen(cmd, stdout=open(logs / 'bridge.log', 'w'),
                              stderr=subprocess.STDOUT, start_new_session=True)
    monitor = None
    if args.contact:
        monitor = subprocess.Popen(
            [str(MONITOR), '--ros-args', '--params-file', str(MONITOR_CONFIG),
             '-p', f'compare:={args.compare}'],
            stdout=open(logs / 'force_monitor.log', 'w'), stderr=subprocess.STDOUT,
            start_new_session=True)
    client = Client()
    latencies, travelled = [], []
    try:
        if not client.move.wait_for_server(timeout_sec=60):
            raise RuntimeError(f'no /ur5/move_linear; see {logs}')
        while client.tcp is None:
            time.sleep(0.05)
        time.sleep(3.0 if args.backend == 'urscript' else 1.0)   # connected, gripper active
        if args.contact:
            contact_trials(args, client, standin, latencies, travelled)
        for k in range(0 if args.contact else args.trials):
            client.beating = True
            time.sleep(0.1)
            z0 = client.tcp.position.z
            handle = client.goal(-0.05, args.speed, guarded=True)
            time.sleep(args.after)
            result_future = handle.get_result_async()
            if args.silence:
                client.beating = False
                t0 = client.last_beat
            else:
                t0 = time.monotonic()
                client.stop.call_async(Trigger.Request())
            result = wait(result_future, 10, 'the stop').result
            latencies.append(time.monotonic() - t0)
            travelled.append(z0 - result.final_pose.position.z)
            print(f'trial {k}: {1000 * latencies[-1]:.1f} ms ({result.message}), descended '
                  f'{1000 * travelled[-1]:.1f} mm', flush=True)
            client.beating = False
            back = client.goal(z0 - client.tcp.position.z, 0.05, guarded=False)
            wait(back.get_result_async(), 20, 'the move back')
    finally:
        client.close()
        for proc in (bridge, monitor):
            if proc is not None:
                proc.send_signal(2)
                proc.wait(15)
        if standin is not None:
            standin.stop()
    ms = sorted(1000 * v for v in latencies)
    if not ms:
        print(f'{args.backend}: no trial ended with the monitor\'s stop')
        return
    how = (' silence' if args.silence else f' contact ({args.compare})' if args.contact
           else '')
    speed = CONTACT_SPEED if args.contact else args.speed
    print(f'{args.backend}{how}: {len(ms)} trials at {1000 * speed:g} mm/s, latency min '
          f'{ms[0]:.1f} / median {statistics.median(ms):.1f} / max {ms[-1]:.1f} ms')


def contact_trials(args, client, standin, latencies, travelled):
    """Descents onto the bench stopped by force_monitor; contact to rest, per trial."""
    start = copy.deepcopy(client.tcp)
    # Beside the racks' pose range, over the bench: x -0.25, y 0.15 (base_link).
    over = client.goal(0.0, 0.1, guarded=False,             # across at the home height,
                       dx=-0.25 - start.position.x, dy=0.15 - start.position.y)
    wait(over.get_result_async(), 30, 'the move over the bench')
    time.sleep(0.2)
    down = client.goal(BENCH_ABOVE - client.tcp.position.z, 0.1, guarded=False)   # then down
    wait(down.get_result_async(), 30, 'the move down to the bench')
    for k in range(args.trials):
        time.sleep(1.5)                      # a second at rest for the monitor's FIFO
        standin.request('contact')           # forget contacts before this descent
        armed = wait(client.arm_monitor.call_async(SetBool.Request(data=True)), 10, 'arm')
        if not armed.success:
            raise RuntimeError(f'force_monitor refused to arm: {armed.message}')
        client.beating = False
        z0 = client.tcp.position.z
        handle = client.goal(0.006 - z0, CONTACT_SPEED, guarded=True, acceleration=0.1)
        result = wait(handle.get_result_async(), 30, 'the descent').result
        arrived = time.time()
        first = standin.request('contact')['first_contact']
        wait(client.arm_monitor.call_async(SetBool.Request(data=False)), 10, 'disarm')
        if first is None:
            raise RuntimeError(f'no contact in the stand-in: {result.message}')
        if result.message != 'stopped by /ur5/stop':
            # Not the monitor's stop (the controller's protective stop, say): the figure
            # would not be the monitor's, and the arm cannot go on without the pendant.
            after = 1000 * (arrived - first['wall'])
            peak = standin.request('truth')['peak_contact_force_since_start']
            print(f'trial {k}: the monitor did not stop the arm; {after:.1f} ms after the first '
                  f'contact the goal ended: {result.message}; peak true force {peak:.0f} N',
                  flush=True)
            break
        latencies.append(arrived - first['wall'])
        travelled.append(z0 - result.final_pose.position.z)
        print(f'trial {k}: {1000 * latencies[-1]:.1f} ms contact to rest ({result.message}), '
              f'TCP stopped at z {1000 * result.final_pose.position.z:.1f} mm', flush=True)
        back = client.goal(BENCH_ABOVE - client.tcp.position.z, 0.05, guarded=False)
        wait(back.get_result_async(), 20, 'the move back')


def run_trials(args):
    """Force trials of the whole graph; contact to stop and to rest of every descent."""
    logs = pathlib.Path(tempfile.mkdtemp(prefix='stop_latency_trials_'))
    clock = 'wall' if args.backend == 'urscript' else 't'
    client = Client()
    insert = SafeActionClient(client.node, InsertVial, '/insert_vial')
    detect = client.node.create_client(DetectRack, '/rack_detector/detect')
    rows = []
    try:
        for seed in args.seeds:
            folder = logs / f'seed_{seed}'
            folder.mkdir()
            records, outcome = force_trial(args, seed, folder, client, insert, detect)
            for r in records:
                pair = contact_latencies(r, clock)
                if pair is None:
                    continue
                walls = contact_latencies(r, 'wall')
                rows.append(dict(seed=seed, to_stop=pair[0], to_rest=pair[1],
                                 wall_to_rest=walls[1] if walls else None,
                                 peak=r['peak_force'], stop_by=r['stop_by']))
                print(f"seed {seed}: contact to stop {1000 * pair[0]:.1f} ms, to rest "
                      f"{1000 * pair[1]:.1f} ms ({clock}), peak true force "
                      f"{r['peak_force']:.0f} N, stop: {r['stop_by']}", flush=True)
            others = [r for r in records if contact_latencies(r, clock) is None]
            print(f'seed {seed}: {outcome}; {len(records)} guarded moves, {len(others)} '
                  f'not stopped after a contact (their goal reached, or stopped in the air)',
                  flush=True)
    finally:
        client.close()
    with open(logs / 'rows.json', 'w') as f:
        json.dump(rows, f, indent=1)
    if not rows:
        print(f'{args.backend}: no descent measured; logs in {logs}')
        return
    print(f'{args.backend}, force trials, seeds {args.seeds[0]}-{args.seeds[-1]}: '
          f'{len(rows)} descents; logs in {logs}')
    hard = [r for r in rows if r['peak'] >= HARD_CONTACT]
    for label, group in (('every descent', rows),
                         (f'descents that met a hard contact (peak >= {HARD_CONTACT:g} N)', hard)):
        print(f'  {label}: {len(group)}')
        for name, key in (('contact to stop', 'to_stop'), ('contact to rest', 'to_rest'),
                          ('contact to rest, wall', 'wall_to_rest'), ('peak force [N]', 'peak')):
            values = sorted(r[key] for r in group if r[key] is not None)
            if not values:
                continue
            scale = 1.0 if key == 'peak' else 1000.0
            print(f'    {name}: min {scale * values[0]:.1f} / median '
                  f'{scale * statistics.median(values):.1f} / max {scale * values[-1]:.1f}')
    by = sorted({r['stop_by'] for r in rows})
    print(f'  stops: {", ".join(by)}')


def force_trial(args, seed, folder, client, insert, detect):
    """One force trial on scene ``seed``: (the contact records of its guarded moves, outcome)."""
    standin, contact_file = None, folder / 'contacts.jsonl'
    if args.backend == 'urscript':
        standin = StandinProcess('127.0.0.44', '--camera', '--seed', str(seed),
                                 log_path=folder / 'standin.log').start()
        system = System(backend='urscript', robot_ip=standin.host, log_dir=folder)
    else:
        system = System(seed=seed, real_time_factor=1.0, log_dir=folder,
                        params={'ur5_bridge': {'contact_log': str(contact_file)}})
    try:
        with system:
            if not insert.wait_for_server(timeout_sec=60):
                raise RuntimeError(f'no /insert_vial; see {folder}')
            wait_for_detection(detect, folder)
            handle = wait(insert.send_goal_async(InsertVial.Goal(modality='force')), 30,
                          'the goal response')
            if not handle.accepted:
                raise RuntimeError('the force trial was refused')
            result = wait(handle.get_result_async(), 600, 'the force trial').result
            outcome = ('inserted' if result.success else
                       f'not inserted ({result.result.failure_reason}: {result.message})')
            outcome += f', {result.result.attempts} descents'
        if standin is not None:
            records = standin.request('contacts')['records']
        else:
            records = [json.loads(line) for line in open(contact_file)]
    finally:
        if standin is not None:
            standin.stop()
    return records, outcome


def wait_for_detection(detect, folder, timeout=60.0):
    """Until the detector has a frame and a TCP pose (a detection at home moves nothing)."""
    deadline = time.monotonic() + timeout
    while True:
        if detect.wait_for_service(timeout_sec=5):
            response = wait(detect.call_async(DetectRack.Request(refine=False)), 30, 'detect')
            if response.success:
                return
        if time.monotonic() > deadline:
            raise RuntimeError(f'the detector never saw the rack; see {folder}')
        time.sleep(0.5)


def seed_list(text):
    """'1-6' or '1,4,9' -> [1, ..]"""
    seeds = []
    for part in text.split(','):
        low, _, high = part.partition('-')
        seeds += list(range(int(low), int(high or low) + 1))
    if not seeds:
        raise argparse.ArgumentTypeError('no seed')
    return seeds


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--backend', choices=('urscript', 'mujoco'), default='urscript')
    parser.add_argument('--trials', type=int, default=10)
    parser.add_argument('--speed', type=float, default=0.01, help='descent speed [m/s]')
    parser.add_argument('--after', type=float, default=0.5, help='stop after [s]')
    parser.add_argument('--silence', action='store_true',
                        help='stop by the monitor falling silent, not by /ur5/stop')
    parser.add_argument('--contact', action='store_true',
                        help='force_monitor stops a descent onto the bench (contact to rest)')
    parser.add_argument('--compare', choices=('fifo_mean', 'sample'), default='fifo_mean',
                        help="force_monitor's compare with --contact: the paper's 1 s FIFO "
                             'mean, or each sample (beyond the paper)')
    parser.add_argument('--trial', action='store_true',
                        help='whole force trials; every descent a contact-to-rest figure')
    parser.add_argument('--seeds', type=seed_list, default=seed_list('1-6'),
                        help="--trial's scenes: '1-6' or '1,4,9'")
    args = parser.parse_args()
    if (args.silence or args.contact) and args.backend != 'urscript':
        parser.error('--silence and --contact are for the urscript path (see the docstring)')
    run(args)


if __name__ == '__main__':
    main()
