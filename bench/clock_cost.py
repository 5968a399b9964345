#!/usr/bin/env python3
"""What a /clock subscription alone costs a node: its CPU, per executor kind.

Starts ``ur5_bridge`` at real-time factor 1 (camera off; /clock at its ``clock_rate``, 125 Hz
by default), then for each executor kind a process whose node has nothing but the
TimeSource's /clock subscription (``use_sim_time``), spinning for ``--seconds``; prints its
CPU time (``time.process_time``) as a share of the wall time.

    . tools/env.sh && python bench/clock_cost.py --seconds 20
    . tools/env.sh && python bench/clock_cost.py --seconds 20 --clock-rate 25
    . tools/env.sh && python bench/clock_cost.py --seconds 20 \
        --kinds 'QueueAwareExecutor(4),QueueAwareExecutor(4)+clock thread'

The kind ``...+clock thread`` is that executor with the node's /clock taken by a thread of
its own (``vial_common.threaded_clock``), as the stack's nodes take it.
"""

import argparse
import os
import pathlib
import signal
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
BRIDGE = ROOT / 'install' / 'ur5_driver_sim' / 'lib' / 'ur5_driver_sim' / 'ur5_bridge'
CONFIG = ROOT / 'install' / 'ur5_driver_sim' / 'share' / 'ur5_driver_sim' / 'config'

SUBSCRIBER = '''
import os, sys, threading, time
import rclpy
from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.experimental import EventsExecutor
from vial_common.executors import QueueAwareExecutor
kind, seconds = sys.argv[1], float(sys.argv[2])
label = kind
rclpy.init()
node = rclpy.create_node('clock_cost', parameter_overrides=[
    Parameter('use_sim_time', Parameter.Type.BOOL, True)])
if kind.endswith('+clock thread'):
    from vial_common.threaded_clock import take_clock_in_a_thread
    take_clock_in_a_thread(node)
    kind = kind[:-len('+clock thread')]
executor = {'SingleThreadedExecutor': SingleThreadedExecutor,
            'QueueAwareExecutor(4)': lambda: QueueAwareExecutor(num_threads=4),
            'MultiThreadedExecutor(4)': lambda: MultiThreadedExecutor(num_threads=4),
            'EventsExecutor': EventsExecutor}[kind]()
executor.add_node(node)
if kind == 'EventsExecutor':
    # rclpy 7.1.6's EventsExecutor.spin() busy-loops here and runs no callback (measured);
    # spinning until a future that never completes works.
    from rclpy.task import Future
    never = Future()
    spin = lambda: executor.spin_until_future_complete(never)  # noqa: E731
else:
    spin = executor.spin
threading.Thread(target=spin, daemon=True).start()
time.sleep(3.0)                                   # discovery, the first /clock
c0, w0, s0 = time.process_time(), time.monotonic(), node.get_clock().now().nanoseconds
time.sleep(seconds)
c1, w1, s1 = time.process_time(), time.monotonic(), node.get_clock().now().nanoseconds
print(f'{label}: CPU {c1 - c0:.2f} s in {w1 - w0:.1f} s wall ({100 * (c1 - c0) / (w1 - w0):.1f} '
      f'% of a core); the node clock advanced {(s1 - s0) / 1e9:.1f} s', flush=True)
os._exit(0)
'''
KINDS = ('SingleThreadedExecutor', 'QueueAwareExecutor(4)', 'MultiThreadedExecutor(4)',
         'EventsExecutor', 'QueueAwareExecutor(4)+clock thread')


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=20.0)
    parser.add_argument('--clock-rate', type=float, default=None,
                        help="the bridge's /clock rate [Hz] (default: its own, 125)")
    parser.add_argument('--kinds', default=','.join(KINDS),
                        help=f'executor kinds, comma-separated (default: all of {KINDS})')
    args = parser.parse_args()
    env = dict(os.environ, ROS_DOMAIN_ID=os.environ.get('ROS_DOMAIN_ID', '87'),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    command = [str(BRIDGE), '--ros-args', '--params-file', str(CONFIG / 'ur5_bridge.yaml'),
               '-p', 'camera_rate:=0.0']
    if args.clock_rate:
        command += ['-p', f'clock_rate:={args.clock_rate}']
    bridge = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.STDOUT, start_new_session=True)
    try:
        time.sleep(8.0)                           # the cell built and stepping
        for kind in args.kinds.split(','):
            subprocess.run([sys.executable, '-c', SUBSCRIBER, kind, str(args.seconds)],
                           env=env, check=True, timeout=args.seconds + 60)
    finally:
        os.killpg(bridge.pid, signal.SIGINT)
        bridge.wait(15)


if __name__ == '__main__':
    main()
