#!/usr/bin/env python3
"""CPU a publishing and a subscribing process spend per image message (issue 15, item 1).

A publisher process sends sensor_msgs/Image messages (reliable, as ``ur5_bridge`` sends the
DIGIT and camera frames) at a fixed rate to a subscriber process that reads them the way
``digit_tracker`` does (a ``vial_common.polled.ThreadedSubscription``); each process's CPU
time (all threads, /proc/self/stat) over the messages after a warm-up is divided by their
count. The two processes get this process's environment plus ``--env`` settings, so runs
with and without one setting compare the middleware's and the allocator's share:

    . tools/env.sh && python bench/image_transport.py                       # DIGIT frames
    . tools/env.sh && python bench/image_transport.py --width 640 --height 480 --rate 20 \
        --count 200                                                         # camera frames
    # glibc's malloc thresholds raised, in both processes (docs/benchmarks.md, "tried"):
    T=glibc.malloc.mmap_threshold=4194304:glibc.malloc.trim_threshold=33554432
    . tools/env.sh && GLIBC_TUNABLES=$T python bench/image_transport.py --env GLIBC_TUNABLES=$T

Use a ROS domain of its own (``ROS_DOMAIN_ID``) when a graph runs beside it.
"""

import argparse
import os
import subprocess
import sys
import time

WARM_UP = 50


def cpu_seconds():
    """CPU time of this process, every thread, user + system [s]."""
    with open('/proc/self/stat') as f:
        fields = f.read().rpartition(')')[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def subscriber(count):
    import rclpy
    from rclpy.qos import QoSReliabilityPolicy
    from sensor_msgs.msg import Image
    from vial_common.polled import ThreadedSubscription
    rclpy.init()
    node = rclpy.create_node('image_transport_sub')
    received = [0]
    start = []

    def on_image(msg):
        received[0] += 1
        if received[0] == WARM_UP:
            start.append(cpu_seconds())

    ThreadedSubscription(node, Image, '/bench/image', on_image, depth=10,
                         reliability=QoSReliabilityPolicy.RELIABLE)
    deadline = time.monotonic() + 120.0
    while received[0] < WARM_UP + count and time.monotonic() < deadline:
        time.sleep(0.01)
    if received[0] < WARM_UP + count:
        print(f'subscriber: only {received[0]} of {WARM_UP + count} messages in 120 s')
        os._exit(1)
    print(f'subscriber: {(cpu_seconds() - start[0]) / count * 1e6:.0f} us of CPU a message',
          flush=True)
    os._exit(0)     # no orderly shutdown needed: the figure is out


def publisher(args):
    import numpy as np
    import rclpy
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from sensor_msgs.msg import Image
    rclpy.init()
    node = rclpy.create_node('image_transport_pub')
    pub = node.create_publisher(Image, '/bench/image',
                                QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE))
    env = dict(os.environ)
    for setting in args.env:
        name, _, value = setting.partition('=')
        env[name] = value
    child = subprocess.Popen([sys.executable, __file__, '--subscriber', str(args.count)],
                             env=env)
    deadline = time.monotonic() + 30.0
    while pub.get_subscription_count() == 0:
        if time.monotonic() > deadline or child.poll() is not None:
            sys.exit('the subscriber was not matched within 30 s')
        time.sleep(0.05)
    time.sleep(1.0)
    msg = Image(height=args.height, width=args.width, encoding='rgb8', step=args.width * 3)
    data = np.random.default_rng(0).integers(0, 256, args.width * args.height * 3,
                                             dtype=np.uint8).tobytes()
    period = 1.0 / args.rate
    start, sent = None, 0
    next_due = time.monotonic()
    while child.poll() is None:
        msg.data = data
        pub.publish(msg)
        sent += 1
        if sent == WARM_UP:
            start, counted = cpu_seconds(), 0
        elif start is not None:
            counted += 1
        next_due += period
        time.sleep(max(0.0, next_due - time.monotonic()))
    if start is None:
        sys.exit(f'the subscriber ended (code {child.returncode}) before the warm-up was sent')
    print(f'publisher: {(cpu_seconds() - start) / max(counted, 1) * 1e6:.0f} us of CPU a '
          f'message ({args.width}x{args.height} rgb8 at {args.rate:g} Hz; '
          f"subscriber's --env {' '.join(args.env) or 'none'})")
    return child.returncode


def main():
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--width', type=int, default=320)
    parser.add_argument('--height', type=int, default=240)
    parser.add_argument('--rate', type=float, default=120.0,
                        help='messages a second (default 120: two DIGITs at 60 Hz)')
    parser.add_argument('--count', type=int, default=1200, help='messages measured')
    parser.add_argument('--env', action='append', default=[], metavar='NAME=VALUE',
                        help="the subscriber's environment differs by this (repeatable; "
                             "the publisher keeps this process's: run it again with the same "
                             'setting exported to compare the publisher)')
    parser.add_argument('--subscriber', type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    for name in ('width', 'height', 'count'):
        if getattr(args, name) < 1:
            parser.error(f'--{name} must be at least 1, got {getattr(args, name)}')
    if not args.rate > 0.0:
        parser.error(f'--rate must be > 0 Hz, got {args.rate}')
    if args.subscriber is not None:
        subscriber(args.subscriber)
        return 0
    return publisher(args)


if __name__ == '__main__':
    sys.exit(main())
