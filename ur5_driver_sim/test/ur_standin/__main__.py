"""Run the controller stand-in as a process: ``python ur5_driver_sim/test/ur_standin HOST``.

It serves, on the loopback address HOST, the controller's RTDE (30004), dashboard (29999)
and script (30003) ports, the Robotiq URCap's socket (63352), and a harness port (30100,
JSON lines, below) through which a test injects faults and reads what the controller did.
With ``--camera`` it also publishes the wrist camera as the RealSense driver would
(``/camera/color/image_raw`` and ``camera_info``, system-clock stamps), rendered from the
same cell, so that the whole graph runs against it. It prints ``standin up`` when ready.

The ur-rtde client holds Python's GIL while it connects, so the stand-in must run in another
process than any ur-rtde client (a thread beside it would stall).

Harness requests (one JSON object a line, one JSON reply a line):
``{"do": "truth"}``, ``{"do": "commands"}`` (every command the control script executed,
with its arguments), ``{"do": "protective_stop"}``, ``{"do": "emergency_stop"}``,
``{"do": "release_emergency_stop"}``, ``{"do": "offline", "seconds": S}``,
``{"do": "lag", "seconds": S}``, ``{"do": "stop_program"}`` (the pendant's stop),
``{"do": "gripper", "refuse_activation": bool}``,
``{"do": "state"}`` (modes, runtime state, clients), ``{"do": "programs"}``,
``{"do": "contact"}`` (the first contact since the last such request: wall time, controller
time and true force, or null; then forgotten), ``{"do": "contacts"}`` (each guarded move's
contact onset, stop and rest since the last such request: ``ur5_driver_sim.contact_log``).
"""

import argparse
import json
import os
import pathlib
import signal
import socket
import sys
import threading
import time

HERE = pathlib.Path(__file__).resolve().parent
# One software-rendering thread: the other core is the control loop's and the graph's.
os.environ.setdefault('LP_NUM_THREADS', '1')
sys.path[:0] = [str(HERE.parent)]

import numpy as np  # noqa: E402

from robotiq_standin import RobotiqStandin  # noqa: E402
from ur_standin.controller import ControllerStandin  # noqa: E402

HARNESS_PORT = 30100


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


class Harness:
    """The JSON-lines port through which a test drives the stand-in."""

    def __init__(self, host, controller, gripper):
        self.controller = controller
        self.gripper = gripper
        self._sock = socket.socket()
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, HARNESS_PORT))
        self._sock.listen(4)
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn):
        with conn, conn.makefile('rw') as stream:
            for line in stream:
                try:
                    reply = self.handle(json.loads(line))
                except Exception as e:  # noqa: B902 - a harness error goes back to the test
                    reply = {'error': repr(e)}
                stream.write(json.dumps(_jsonable(reply)) + '\n')
                stream.flush()

    def handle(self, request):
        c, do = self.controller, request['do']
        if do == 'truth':
            return c.truth()
        if do == 'commands':
            return {'commands': c.commands, 'unsupported': c.unsupported}
        if do == 'programs':
            return {'programs': c.programs}
        if do == 'state':
            return {'robot_mode': c.robot_mode, 'safety_mode': c.safety_mode,
                    'runtime_state': c.runtime_state, 'rtde_clients': c.rtde.client_count,
                    'motion': c.motion_active(), 'time': c.cell.time,
                    'gripper_requests': len(self.gripper.requests)}
        if do == 'protective_stop':
            c.protective_stop('requested by the test harness')
        elif do == 'emergency_stop':
            c.emergency_stop()
            self.gripper.emergency_stop()
        elif do == 'release_emergency_stop':
            c.release_emergency_stop()
            self.gripper.clear_emergency_stop()
        elif do == 'offline':
            c.offline(float(request['seconds']))
            self.gripper.drop_connections()
        elif do == 'contact':
            first, c.first_contact = c.first_contact, None
            return {'first_contact': first}
        elif do == 'contacts':
            return {'records': c.contact_records()}
        elif do == 'stop_program':
            c.stop_program()
        elif do == 'lag':
            c.set_lag(float(request['seconds']))
        elif do == 'gripper':
            self.gripper.refuse_activation = bool(request.get('refuse_activation', False))
        else:
            return {'error': f'unknown request {do!r}'}
        return {'ok': True}


class CameraPublisher:
    """The wrist RealSense's stand-in: frames of the cell on the driver's topics."""

    def __init__(self):
        import rclpy
        from rclpy.qos import QoSProfile, QoSReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image
        from ur5_driver_sim.bridge_messages import camera_info_msg, image_msg, stamp_of
        rclpy.init()
        self._rclpy = rclpy
        self.node = rclpy.create_node('camera_standin')
        frames = QoSProfile(depth=2, reliability=QoSReliabilityPolicy.RELIABLE)
        self._image = self.node.create_publisher(Image, '/camera/color/image_raw', frames)
        self._info = self.node.create_publisher(CameraInfo, '/camera/color/camera_info',
                                                frames)
        self._image_msg, self._info_msg, self._stamp_of = image_msg, camera_info_msg, stamp_of

    def __call__(self, rgb, k, exposure):
        # Stamped with the instant the frame shows (as a camera stamps its exposure), not
        # the later one of its publication: the detector pairs it with the TCP pose then.
        stamp = self._stamp_of(exposure)
        image = self._image_msg(rgb, stamp, 'camera_color_optical_frame')
        self._image.publish(image)
        self._info.publish(self._info_msg(k, image.header, image.width, image.height))

    def close(self):
        self.node.destroy_node()
        self._rclpy.try_shutdown()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('host', help='loopback address to serve on, e.g. 127.0.0.2')
    parser.add_argument('--scenario', default='reference')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='scenario override')
    parser.add_argument('--camera', action='store_true',
                        help='publish the wrist camera over ROS (as the RealSense driver)')
    parser.add_argument('--protective-force', type=float, default=150.0,
                        help='protective stop above this TCP force [N] (CB3 default 150)')
    args = parser.parse_args(argv)
    import yaml
    overrides = {k: yaml.safe_load(v) for k, v in (s.split('=', 1) for s in args.set)}
    camera = CameraPublisher() if args.camera else None
    controller = ControllerStandin(
        args.host, scenario=args.scenario, seed=args.seed, overrides=overrides,
        protective_force=args.protective_force, render_camera=camera is not None,
        on_camera=camera, log=lambda m: print(f'[standin] {m}', flush=True))
    controller.start()
    gripper = RobotiqStandin(args.host, controller.cell, gripper_lock=controller._lock).start()
    Harness(args.host, controller, gripper)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print(f'standin up on {args.host} (pid {os.getpid()})', flush=True)
    while not stop.wait(0.2):
        pass
    gripper.stop()
    controller.stop()
    if camera is not None:
        camera.close()
    time.sleep(0.1)


if __name__ == '__main__':
    main()
