#!/usr/bin/env python3
"""CPU of the ``digit_tracker`` node alone per DIGIT frame, fed as the simulated cell feeds it.

Starts the installed ``digit_tracker`` (its shipped parameters and the simulated cell's
calibration, ``use_sim_time``, as ``vial_system`` starts it), and feeds it from this process:
``/clock`` at 125 Hz and both DIGITs' 320x240 frames at 60 Hz each (frames of the simulated
gel with nothing on it, from ``DigitRenderer``, stamped with the clock), paced in wall time.
Once the tracker has its reference set (``~/capture_reference``), the tracker's CPU time (all
threads, /proc/<pid>/stat) over ``--seconds`` is divided by the frames sent meanwhile. The
rest of the graph is absent, so the figure is the node's own cost, not its share of a loaded
host's: run it alone.

    . tools/env.sh && python bench/tracker_cpu.py --seconds 20

Use a ROS domain of its own (``ROS_DOMAIN_ID``).
"""

import argparse
import os
import pathlib
import signal
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHARE = ROOT / 'install' / 'vial_tactile' / 'share' / 'vial_tactile' / 'config'
TRACKER = ROOT / 'install' / 'vial_tactile' / 'lib' / 'vial_tactile' / 'digit_tracker'
CLOCK_RATE = 125.0
FRAME_RATE = 60.0
BANK = 16       # distinct noisy frames a sensor, sent in turn

sys.path[:0] = [str(ROOT / 'bench')]
from trial_cpu import cpu_seconds  # noqa: E402  (the same /proc reading as the graph's)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seconds', type=float, default=20.0, help='measured wall time')
    parser.add_argument('--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='another parameter of the tracker (repeatable)')
    args = parser.parse_args()
    if not args.seconds > 0.0:
        parser.error(f'--seconds must be > 0, got {args.seconds}')

    import rclpy
    from rclpy.qos import QoSProfile, QoSReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image
    from std_srvs.srv import Trigger
    from ur5_driver_sim.digit_render import DigitRenderer
    from vial_common import dds

    command = [str(TRACKER), '--ros-args', '--params-file', str(SHARE / 'digit_tracker.yaml'),
               '-p', 'use_sim_time:=true',
               '-p', f"calibration_file:={SHARE / 'digit_calibration_sim.yaml'}"]
    for param in args.param:
        command += ['-p', param]
    tracker = subprocess.Popen(command, env=dds.with_profile(os.environ.copy()),
                               stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                               start_new_session=True)
    rclpy.init()
    node = rclpy.create_node('tracker_cpu_feeder')
    try:
        clock_pub = node.create_publisher(Clock, '/clock', 10)
        frames = QoSProfile(depth=5, reliability=QoSReliabilityPolicy.RELIABLE)
        sensors = ('left', 'right')
        pubs = {s: node.create_publisher(Image, f'/digit/{s}/image_raw', frames)
                for s in sensors}
        bank = {}
        for k, s in enumerate(sensors):
            renderer = DigitRenderer(seed=k)
            bank[s] = [renderer.render(None).tobytes() for _ in range(BANK)]
        capture = node.create_client(Trigger, '/digit_tracker/capture_reference')
        future = None
        sent = 0
        start_cpu = start_sent = None
        t0 = time.monotonic()
        next_clock = next_frame = 0.0
        while True:
            now = time.monotonic() - t0
            if tracker.poll() is not None:
                sys.exit(f'digit_tracker exited with code {tracker.returncode}')
            stamp = rclpy.time.Time(seconds=now).to_msg()
            if now >= next_clock:
                clock_pub.publish(Clock(clock=stamp))
                next_clock += 1.0 / CLOCK_RATE
            if now >= next_frame:
                for s in sensors:
                    msg = Image(height=240, width=320, encoding='rgb8', step=960)
                    msg.header.stamp = stamp
                    msg.header.frame_id = f'digit_{s}'
                    msg.data = bank[s][sent % BANK]
                    pubs[s].publish(msg)
                sent += 1
                next_frame += 1.0 / FRAME_RATE
            if future is None and now > 3.0 and capture.service_is_ready():
                future = capture.call_async(Trigger.Request())
            if future is not None and future.done() and start_cpu is None:
                if not future.result().success:
                    sys.exit(f'capture_reference refused: {future.result().message}')
                start_cpu, start_sent, start_wall = cpu_seconds(tracker.pid), sent, now
            if start_cpu is not None and now - start_wall >= args.seconds:
                cpu = cpu_seconds(tracker.pid) - start_cpu
                frames_sent = 2 * (sent - start_sent)
                print(f'digit_tracker: {cpu:.2f} s of CPU in {now - start_wall:.1f} s '
                      f'({100.0 * cpu / (now - start_wall):.1f} % of a core), '
                      f'{1e3 * cpu / frames_sent:.2f} ms a frame over {frames_sent} frames')
                return 0
            if now > 60.0 + args.seconds:
                sys.exit('no reference set within 60 s')
            rclpy.spin_once(node, timeout_sec=0.0)
            time.sleep(max(0.0, min(next_clock, next_frame) - (time.monotonic() - t0)))
    finally:
        os.killpg(tracker.pid, signal.SIGINT)
        try:
            tracker.wait(10.0)
        except subprocess.TimeoutExpired:
            os.killpg(tracker.pid, signal.SIGKILL)
        node.destroy_node()
        rclpy.shutdown()


if __name__ == '__main__':
    sys.exit(main())
