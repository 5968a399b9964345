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

    . tools/env.sh && python bench/stop_latency.py --backend urscript --trials 10
    . tools/env.sh && python bench/stop_latency.py --backend urscript --trials 10 --silence
    . tools/env.sh && python bench/stop_latency.py --backend mujoco --trials 10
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
from std_srvs.srv import Trigger  # noqa: E402
from ur_standin.harness import StandinProcess  # noqa: E402
from vial_common.action_client import SafeActionClient  # noqa: E402
from vial_common.executors import QueueAwareExecutor  # noqa: E402
from vial_msgs.action import MoveLinear  # noqa: E402
from vial_msgs.msg import MonitorHeartbeat  # noqa: E402

BRIDGE = ROOT / 'install' / 'ur5_driver_sim' / 'lib' / 'ur5_driver_sim' / 'ur5_bridge'
CONFIG = ROOT / 'install' / 'ur5_driver_sim' / 'share' / 'ur5_driver_sim' / 'config'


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

    def goal(self, dz, speed, guarded):
        target = copy.deepcopy(self.tcp)
        target.position.z += dz
        handle = wait(self.move.send_goal_async(MoveLinear.Goal(
            target=target, speed=speed, acceleration=0.5, guarded=guarded)), 20, 'goal')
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
    client = Client()
    latencies, travelled = [], []
    try:
        if not client.move.wait_for_server(timeout_sec=60):
            raise RuntimeError(f'no /ur5/move_linear; see {logs}')
        while client.tcp is None:
            time.sleep(0.05)
        time.sleep(3.0 if args.backend == 'urscript' else 1.0)   # connected, gripper active
        for k in range(args.trials):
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
        bridge.send_signal(2)
        bridge.wait(15)
        if standin is not None:
            standin.stop()
    ms = sorted(1000 * v for v in latencies)
    print(f'{args.backend}{" silence" if args.silence else ""}: {len(ms)} trials at '
          f'{1000 * args.speed:g} mm/s, latency min {ms[0]:.1f} / median '
          f'{statistics.median(ms):.1f} / max {ms[-1]:.1f} ms')


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--backend', choices=('urscript', 'mujoco'), default='urscript')
    parser.add_argument('--trials', type=int, default=10)
    parser.add_argument('--speed', type=float, default=0.01, help='descent speed [m/s]')
    parser.add_argument('--after', type=float, default=0.5, help='stop after [s]')
    parser.add_argument('--silence', action='store_true',
                        help='stop by the monitor falling silent, not by /ur5/stop')
    args = parser.parse_args()
    if args.silence and args.backend != 'urscript':
        parser.error('--silence measures the urscript watchdog (the mujoco path holds time)')
    run(args)


if __name__ == '__main__':
    main()
