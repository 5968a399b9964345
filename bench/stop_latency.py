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

    . tools/env.sh && python bench/stop_latency.py --backend urscript --trials 10
    . tools/env.sh && python bench/stop_latency.py --backend urscript --trials 10 --silence
    . tools/env.sh && python bench/stop_latency.py --backend mujoco --trials 10
    . tools/env.sh && python bench/stop_latency.py --backend urscript --trials 10 --contact
"""

import argparse
import copy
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
from vial_msgs.action import MoveLinear  # noqa: E402
from vial_msgs.msg import MonitorHeartbeat  # noqa: E402

BRIDGE = ROOT / 'install' / 'ur5_driver_sim' / 'lib' / 'ur5_driver_sim' / 'ur5_bridge'
CONFIG = ROOT / 'install' / 'ur5_driver_sim' / 'share' / 'ur5_driver_sim' / 'config'
MONITOR = ROOT / 'install' / 'vial_insertion' / 'lib' / 'vial_insertion' / 'force_monitor'
MONITOR_CONFIG = (ROOT / 'install' / 'vial_insertion' / 'share' / 'vial_insertion' / 'config' /
                  'force_monitor.yaml')
CONTACT_SPEED = 0.02     # [m/s] the orchestrator's motion.descent_speed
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
    args = parser.parse_args()
    if (args.silence or args.contact) and args.backend != 'urscript':
        parser.error('--silence and --contact are for the urscript path (see the docstring)')
    run(args)


if __name__ == '__main__':
    main()
