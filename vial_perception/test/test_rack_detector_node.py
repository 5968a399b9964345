"""rack_detector on a real ROS graph, the test standing in for the camera and the arm.

The installed node runs with its defaults (wall clock, shipped weights). The test publishes
``/ur5/tcp_pose`` at 100 Hz and ``/camera/color/camera_info`` and ``/camera/color/image_raw``
at 10 Hz, stamped with the current time, while it waits for the service's answer: images
rendered from the simulated cell at home (or synthetic ones for the bad-input cases). It
checks that every bad input is a ``success: false`` with its reason while the node lives on.
"""

import threading
import time

import mujoco
import numpy as np
import pytest
from rclpy.qos import QoSProfile, QoSReliabilityPolicy

from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo, Image
from vial_msgs.msg import RackDetection
from vial_msgs.srv import DetectRack

from vial_perception import geometry

pytestmark = pytest.mark.ros

# Deep enough that a reliable keep-last writer never overwrites a sample a loaded host has
# not delivered yet.
RELIABLE = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE)
POSES = QoSProfile(depth=100, reliability=QoSReliabilityPolicy.RELIABLE)
SEED = 500010


@pytest.fixture(scope='module')
def frames():
    """Home-view renders of the cell: a normal scene, every slot occupied, no rack."""
    from ur5_driver_sim import cell_model
    from ur5_driver_sim.cell import Cell
    from ur5_driver_sim.scenario import load_scenario
    scenario = load_scenario('reference')
    cell = Cell(scenario)
    try:
        truth = cell.reset(SEED)
        out = dict(tcp=cell.tcp_pose(), K=cell.camera_intrinsics(), truth=truth,
                   camera_true=cell.camera_pose(true=True))
        out['scene'] = cell.render_camera()
        full = cell_model.SceneSample(rack_xy=tuple(truth['rack_pose'][:2, 3]),
                                      rack_yaw=0.3, rack_height=0.02,
                                      occupied=(True,) * len(truth['slot_occupied']))
        cell_model.apply_scene(cell.model, scenario, full)
        mujoco.mj_forward(cell.model, cell.data)
        out['occupied'] = cell.render_camera()
        away = cell_model.SceneSample(rack_xy=(0.4, 0.5), rack_yaw=0.0, rack_height=0.02,
                                      occupied=(False,) * len(truth['slot_occupied']))
        cell_model.apply_scene(cell.model, scenario, away)
        mujoco.mj_forward(cell.model, cell.data)
        out['bench'] = cell.render_camera()
    finally:
        cell.close()
    return out


@pytest.fixture(scope='module')
def detector_node(module_nodes):
    # A generous companion timeout: on a loaded CI host the node's pose callbacks once lagged
    # the image by over the default 1 s (the answer was then a correct 'no pose' refusal).
    proc = module_nodes.start('vial_perception', 'rack_detector',
                              params={'image_timeout': 1.0, 'companion_timeout': 5.0})
    yield proc, module_nodes
    assert proc.poll() is None, 'rack_detector died:\n' + module_nodes.output(proc)


class FakeSensors:
    """Publishes the TCP pose at 100 Hz and camera_info and image at 10 Hz while running."""

    def __init__(self, ros_client, frames):
        node = ros_client.node
        self._node = node
        self._frames = frames
        self._pub_pose = node.create_publisher(PoseStamped, '/ur5/tcp_pose', POSES)
        self._pub_info = node.create_publisher(CameraInfo, '/camera/color/camera_info',
                                               RELIABLE)
        self._pub_image = node.create_publisher(Image, '/camera/color/image_raw', RELIABLE)
        self.detections = []
        self.debug = []
        node.create_subscription(RackDetection, '/rack_detector/detection',
                                 self.detections.append, RELIABLE)
        node.create_subscription(Image, '/rack_detector/debug_image', self.debug.append,
                                 RELIABLE)
        self._thread = None
        self._running = False
        # A software-triggered camera, as the simulated one under vial_system: with
        # ``triggered`` a frame is published only after a /camera/trigger request.
        from std_srvs.srv import Trigger
        self.triggered = False
        self.requests = self.images_sent = 0
        node.create_service(Trigger, '/camera/trigger', self._on_trigger)

    def _on_trigger(self, request, response):
        self.requests += 1
        response.success, response.message = True, 'the next frame'
        return response

    def wait_matched(self, timeout=30.0):
        """Wait until the node subscribes to all three topics (samples before are lost)."""
        deadline = time.monotonic() + timeout
        for pub in (self._pub_pose, self._pub_info, self._pub_image):
            while pub.get_subscription_count() < 1:
                assert time.monotonic() < deadline, f'nobody subscribes to {pub.topic_name}'
                time.sleep(0.02)

    def warm_up(self, seconds=0.5, pose=True):
        """Publish pose and camera_info (no image) a while: the first samples of a freshly
        matched publisher can be lost on this middleware, and a detection must then not fall
        back on the camera_info or poses a previous test left in the node."""
        self.start(None, pose=pose)
        time.sleep(seconds)
        self.stop()

    def start(self, image=None, encoding='rgb8', info=True, pose=True, info_size=None):
        self.stop()
        self._running = True
        self._thread = threading.Thread(
            target=self._loop, args=(image, encoding, info, pose, info_size), daemon=True)
        self._thread.start()

    def stop(self):
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None

    def _loop(self, image, encoding, info, pose, info_size):
        # Like the bridge: the TCP pose at a high rate (100 Hz here, 125 Hz there), each
        # camera frame and its camera_info (10 Hz here) stamped as one of the pose samples.
        K = self._frames['K']
        T = self._frames['tcp']
        x, y, z, w = geometry.matrix_quaternion(T[:3, :3])
        tick = 0
        answered = 0
        while self._running:
            stamp = self._node.get_clock().now().to_msg()
            if pose:
                msg = PoseStamped()
                msg.header.stamp, msg.header.frame_id = stamp, 'base_link'
                msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = \
                    (float(v) for v in T[:3, 3])
                o = msg.pose.orientation
                o.x, o.y, o.z, o.w = float(x), float(y), float(z), float(w)
                self._pub_pose.publish(msg)
            if tick % 10 == 0:
                if info:
                    msg = CameraInfo()
                    msg.header.stamp = stamp
                    msg.width, msg.height = info_size or (K['width'], K['height'])
                    msg.k = [K['fx'], 0.0, K['cx'], 0.0, K['fy'], K['cy'], 0.0, 0.0, 1.0]
                    self._pub_info.publish(msg)
                if image is not None and (not self.triggered or self.requests > answered):
                    answered = self.requests
                    self.images_sent += 1
                    msg = Image()
                    msg.header.stamp = stamp
                    msg.header.frame_id = 'camera_color_optical_frame'
                    msg.height, msg.width = image.shape[:2]
                    channels = 1 if image.ndim == 2 else image.shape[2]
                    msg.encoding = encoding
                    msg.step = msg.width * channels
                    msg.data = np.ascontiguousarray(image).tobytes()
                    self._pub_image.publish(msg)
            tick += 1
            time.sleep(0.01)


@pytest.fixture
def sensors(ros_client, frames, detector_node):
    fake = FakeSensors(ros_client, frames)
    client = ros_client.node.create_client(DetectRack, '/rack_detector/detect')
    ros_client.wait_for_service(client, timeout=60)
    fake.wait_matched()
    yield fake, client
    fake.stop()


def _detect(ros_client, client, refine=False):
    return ros_client.call(client, DetectRack.Request(refine=refine), timeout=20)


def test_fresh_node_refuses_without_image_camera_info_or_pose(ros_client, sensors, frames):
    fake, client = sensors
    response = _detect(ros_client, client)
    assert not response.success
    assert 'no image received' in response.message
    fake.start(frames['scene'], info=False, pose=False)
    response = _detect(ros_client, client)
    assert not response.success and 'no camera_info' in response.message
    fake.warm_up(pose=False)
    fake.start(frames['scene'], info=True, pose=False)
    response = _detect(ros_client, client)
    assert not response.success and 'no /ur5/tcp_pose' in response.message
    assert response.detection.target_index == -1


def test_wrong_encoding_and_wrong_size_are_refused(ros_client, sensors, frames):
    fake, client = sensors
    fake.warm_up()
    grey = np.ascontiguousarray(frames['scene'][:, :, 0])
    fake.start(grey, encoding='mono8')
    response = _detect(ros_client, client)
    assert not response.success and "encoding 'mono8' is not supported" in response.message
    fake.start(frames['scene'][::2, ::2])
    response = _detect(ros_client, client)
    assert not response.success and 'camera_info says 640 x 480' in response.message
    fake.start(frames['scene'], info_size=(320, 240))
    response = _detect(ros_client, client)
    assert not response.success and 'camera_info says 320 x 240' in response.message


def test_no_rack_in_view_and_every_slot_occupied(ros_client, sensors, frames, detector_node):
    fake, client = sensors
    fake.warm_up()
    fake.start(frames['bench'])
    response = _detect(ros_client, client)
    assert not response.success and response.message.startswith('no rack in view')
    proc, procs = detector_node
    deadline = time.monotonic() + 10
    while 'failed: no rack in view' not in procs.output(proc):   # and a log line says so
        assert time.monotonic() < deadline, procs.output(proc)
        time.sleep(0.05)
    fake.start(frames['occupied'])
    response = _detect(ros_client, client)
    assert not response.success
    assert response.message.startswith('every detected slot is occupied'), response.message
    assert len(response.detection.candidates) > 0


def test_detects_a_vacant_slot_and_publishes(ros_client, sensors, frames, detector_node):
    fake, client = sensors
    fake.warm_up()
    fake.start(frames['scene'])
    for refine in (False, True):
        response = _detect(ros_client, client, refine)
        assert response.success, response.message
        d = response.detection
        assert d.refined == refine and d.header.frame_id == 'base_link'
        assert 0 <= d.target_index < len(d.candidates)
        assert abs(d.rack_height - 0.02) < 1e-12 and abs(d.target.z - 0.02) < 1e-12
        truth = frames['truth']
        centres = np.asarray(truth['slot_centres'])[:, :2]
        distance = np.hypot(*(centres - (d.target.x, d.target.y)).T)
        slot = int(np.argmin(distance))
        # Within the hand-eye calibration error of the campaign (about 1.5 mm) of a vacant
        # slot's centre.
        assert distance[slot] < 0.004 and not truth['slot_occupied'][slot]
        assert 0 < d.bound_width <= 0.025 and 0 < d.bound_height <= 0.025
        assert 1 <= len(d.neighbour_indices) <= 8
        candidate = d.candidates[d.target_index]
        assert candidate.p_in_rack > 0.5 and 0.25 < candidate.score <= candidate.p_in_rack
        # The camera pose used is the calibrated one: TCP x inv(tool) x mount.
        p = d.camera_pose.position
        tool = geometry.transform((0, 0, 0.15))
        mount = geometry.transform((0, -0.09, 0.04))
        expected = geometry.camera_from_tcp(frames['tcp'], tool, mount)
        assert np.allclose((p.x, p.y, p.z), expected[:3, 3], atol=1e-6)
    deadline = time.monotonic() + 5
    while (len(fake.detections) < 2 or not fake.debug) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert fake.detections and fake.detections[-1].success
    assert fake.debug and fake.debug[-1].encoding == 'rgb8' and fake.debug[-1].width == 640


def test_a_triggered_camera_is_asked_for_the_frame_the_detection_needs(
        ros_client, sensors, frames):
    # The simulated camera under vial_system renders only the frames asked for: the
    # detector asks through /camera/trigger and detects from the frame that comes.
    fake, client = sensors
    fake.warm_up()
    fake.triggered = True
    try:
        fake.start(frames['scene'])
        time.sleep(0.5)
        assert fake.images_sent == 0            # nobody asked: no frame
        response = _detect(ros_client, client)
        assert response.success, response.message
        assert fake.requests >= 1 and 1 <= fake.images_sent <= fake.requests
    finally:
        fake.triggered = False


# --- the hand-eye calibration file ------------------------------------------------------------

def _calibration(tmp_path, name, **camera):
    from vial_perception import hand_eye
    intrinsics = hand_eye.Intrinsics.from_values(
        camera.get('width', 640), camera.get('height', 480),
        [camera.get('fx', 615.0), 0, 320.0, 0, 615.0, 240.0, 0, 0, 1])
    X = geometry.transform((0.001, -0.091, 0.0395), (0.0, 0.001, 0.0))
    return hand_eye.write_calibration(tmp_path / name, X, intrinsics), X


def test_the_calibrated_mount_is_used_another_cameras_is_refused_a_bad_file_stops_the_node(
        ros_client, sensors, frames, nodes, tmp_path):
    fake, _ = sensors
    good, X = _calibration(tmp_path, 'good.yaml')
    other, _ = _calibration(tmp_path, 'other.yaml', width=1280, height=720)
    bad = tmp_path / 'bad.yaml'
    bad.write_text('format: vial_perception/hand_eye_calibration\nversion: 1\nmount_xyz: [\n')
    # Started together: their imports (torch) overlap.
    stopped = nodes.start('vial_perception', 'rack_detector', '-r', '__node:=detector_bad',
                          params={'camera_calibration_file': str(bad)})
    clients = {}
    for name, path in (('good', good), ('other', other)):
        nodes.start('vial_perception', 'rack_detector', '-r', f'__node:=detector_{name}',
                    '-r', f'/rack_detector/detect:=/{name}/detect',
                    params={'camera_calibration_file': str(path), 'image_timeout': 1.0,
                            'companion_timeout': 5.0, 'publish_debug_image': False})
        clients[name] = ros_client.node.create_client(DetectRack, f'/{name}/detect')
    for client in clients.values():
        ros_client.wait_for_service(client, timeout=60)
    # A file that cannot be read stops the node at start, naming the file and the fault.
    assert stopped.wait(60) != 0
    assert f'camera_calibration_file: hand-eye calibration {bad} is not valid YAML' in \
        nodes.output(stopped)
    fake.wait_matched()
    fake.warm_up()
    fake.start(frames['scene'])
    response = _detect(ros_client, clients['good'])
    assert response.success, response.message
    p = response.detection.camera_pose.position
    expected = geometry.camera_from_tcp(frames['tcp'], geometry.transform((0, 0, 0.15)), X)
    assert np.allclose((p.x, p.y, p.z), expected[:3, 3], atol=1e-6)
    response = _detect(ros_client, clients['other'])
    assert not response.success
    assert 'camera_calibration_file does not fit this camera' in response.message
    assert 'made with a 1280 x 720 camera, this one is 640 x 480' in response.message
