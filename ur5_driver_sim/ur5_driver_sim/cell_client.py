"""A small blocking client of ur5_bridge's interfaces, for the demo, tools and tests.

It spins its own node in a background executor so that its blocking calls (a move, a gripper
command) can wait on futures from any thread without deadlocking.
"""

import threading
import time

import numpy as np
import rclpy
from vial_common.action_client import SafeActionClient
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data, QoSDurabilityPolicy, QoSProfile
from rclpy.qos import QoSReliabilityPolicy

from geometry_msgs.msg import Pose, PoseStamped, WrenchStamped
from sensor_msgs.msg import Image
from std_srvs.srv import SetBool, Trigger
from vial_msgs.action import MoveLinear
from vial_msgs.msg import SceneTruth
from vial_msgs.srv import AdvanceTime, GetScene, Gripper, ResetScene

from ur5_driver_sim.bridge_messages import matrix_of, pose_msg, seconds_of


class CellClientError(RuntimeError):
    """A call to the bridge failed or timed out."""


class CellClient:
    """Blocking access to /ur5/*, /sim/* and the camera."""

    def __init__(self, node_name='cell_client', context=None):
        """Create the node in ``context`` (a fresh one by default) and start spinning."""
        self.context = context or rclpy.Context()
        if not self.context.ok():
            rclpy.init(context=self.context)
        self.node = rclpy.create_node(node_name, context=self.context,
                                      parameter_overrides=[])
        self._move = SafeActionClient(self.node, MoveLinear, '/ur5/move_linear')
        self._stop = self.node.create_client(Trigger, '/ur5/stop')
        self._gripper = self.node.create_client(Gripper, '/ur5/gripper')
        self._reset = self.node.create_client(ResetScene, '/sim/reset')
        self._scene = self.node.create_client(GetScene, '/sim/scene')
        self._hold = self.node.create_client(SetBool, '/sim/hold')
        self._advance = self.node.create_client(AdvanceTime, '/sim/advance')
        self._latest = {}
        self._cond = threading.Condition()
        latched = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                             durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(PoseStamped, '/ur5/tcp_pose',
                                      lambda m: self._store('tcp', m), qos_profile_sensor_data)
        self.node.create_subscription(WrenchStamped, '/ur5/wrench',
                                      lambda m: self._store('wrench', m), qos_profile_sensor_data)
        # Camera frames reliably: best effort drops most 0.9 MB frames on this middleware.
        self.node.create_subscription(Image, '/camera/color/image_raw',
                                      lambda m: self._store('image', m), 2)
        self.node.create_subscription(SceneTruth, '/sim/truth',
                                      lambda m: self._store('truth', m), latched)
        # One thread: callers block on futures from their own threads, never in a callback.
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def _store(self, key, msg):
        with self._cond:
            self._latest[key] = msg
            self._cond.notify_all()

    # Waiting ---------------------------------------------------------------------------

    def wait_ready(self, timeout=60.0):
        """Wait until every bridge interface is served and the state streams."""
        deadline = time.monotonic() + timeout
        for client, name in ((self._stop, '/ur5/stop'), (self._gripper, '/ur5/gripper'),
                             (self._reset, '/sim/reset')):
            if not client.wait_for_service(timeout_sec=max(0.1, deadline - time.monotonic())):
                raise CellClientError(f'service {name} not available after {timeout} s')
        if not self._move.wait_for_server(timeout_sec=max(0.1, deadline - time.monotonic())):
            raise CellClientError(f'action /ur5/move_linear not available after {timeout} s')
        self.latest('tcp', timeout=max(0.1, deadline - time.monotonic()))

    def latest(self, key, newer_than=None, timeout=10.0):
        """The newest message of a stream ('tcp', 'wrench', 'image', 'truth').

        With ``newer_than`` (simulated seconds) wait for one stamped after that time.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                msg = self._latest.get(key)
                if msg is not None and (newer_than is None
                                        or seconds_of(msg.header.stamp) > newer_than):
                    return msg
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise CellClientError(f'no {key} message within {timeout} s')
                self._cond.wait(remaining)

    def sim_time(self):
        """Simulated time of the newest TCP pose [s]."""
        return seconds_of(self.latest('tcp').header.stamp)

    def tcp_matrix(self):
        """Newest TCP pose as a 4x4 matrix."""
        return matrix_of(self.latest('tcp').pose)

    def _wait(self, future, timeout, what):
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise CellClientError(f'{what} did not finish within {timeout} s')
            time.sleep(0.002)
        return future.result()

    # Calls -----------------------------------------------------------------------------

    def reset(self, seed, timeout=30.0, hold=False):
        """Reset the scene (``hold``: its time held from its start); return the response."""
        return self._wait(self._reset.call_async(ResetScene.Request(seed=seed, hold=hold)),
                          timeout, '/sim/reset')

    def hold(self, on, timeout=30.0):
        """Hold simulated time between commands (or let it run free); the SetBool response."""
        return self._wait(self._hold.call_async(SetBool.Request(data=on)), timeout,
                          '/sim/hold')

    def advance(self, seconds=0.0, digit_frames=0, until_released_by='', timeout=30.0):
        """Let held time run on (/sim/advance); return the AdvanceTime response."""
        request = AdvanceTime.Request(seconds=float(seconds), digit_frames=int(digit_frames),
                                      until_released_by=until_released_by,
                                      timeout=float(timeout))
        return self._wait(self._advance.call_async(request), timeout + 5.0, '/sim/advance')

    def scene(self, timeout=30.0):
        """The scene now (the GetScene response's SceneTruth)."""
        return self._wait(self._scene.call_async(GetScene.Request()), timeout,
                          '/sim/scene').truth

    def gripper(self, command, width=0.0, speed=0.0, force=0.0, timeout=30.0):
        """Send a gripper command; return the Gripper response."""
        req = Gripper.Request(command=command, width=float(width), speed=float(speed),
                              force=float(force))
        return self._wait(self._gripper.call_async(req), timeout, '/ur5/gripper')

    def stop(self, timeout=30.0):
        """Call /ur5/stop."""
        return self._wait(self._stop.call_async(Trigger.Request()), timeout, '/ur5/stop')

    def send_move(self, target, speed, acceleration, guarded=False, feedback=None,
                  timeout=30.0, force_mode_force=0.0):
        """Send a move goal (a 4x4 matrix or a Pose); return its handle (None if rejected).

        ``force_mode_force`` > 0: a force-mode descent (MoveLinear's field).
        """
        if not isinstance(target, Pose):
            target = pose_msg(np.asarray(target, dtype=float))
        goal = MoveLinear.Goal(target=target,
                               speed=float(speed), acceleration=float(acceleration),
                               guarded=guarded, force_mode_force=float(force_mode_force))
        handle = self._wait(self._move.send_goal_async(goal, feedback_callback=feedback),
                            timeout, 'move_linear goal')
        return handle if handle.accepted else None

    def move(self, target, speed, acceleration, guarded=False, timeout=120.0,
             force_mode_force=0.0):
        """Move linearly and wait; return the MoveLinear result (raise if rejected)."""
        handle = self.send_move(target, speed, acceleration, guarded,
                                force_mode_force=force_mode_force)
        if handle is None:
            raise CellClientError('move_linear goal rejected')
        return self._wait(handle.get_result_async(), timeout, 'move_linear').result

    def result_of(self, handle, timeout=120.0):
        """Wait for a goal handle's result."""
        return self._wait(handle.get_result_async(), timeout, 'move_linear')

    def close(self):
        """Stop spinning and shut the context down."""
        self._executor.shutdown(timeout_sec=5)
        self._thread.join(timeout=5)
        self._move.destroy()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
