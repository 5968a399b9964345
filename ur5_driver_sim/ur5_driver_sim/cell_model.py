"""MJCF of the simulated vial-insertion cell, built from a scenario and a scene sample.

The model's world frame is ``base_link`` (the UR5 DH base frame); the bench top is its z = 0
plane. Sections follow MuJoCo Menagerie's order (compiler, option, visual, default, asset,
worldbody, equality, actuator, sensor, keyframe), angles are radians (every rotation is
written as a quaternion anyway), and geoms use two families of default classes: ``visual``
(no contacts, group 2) and ``collision`` (group 3; its sub-classes set the contact bits and
materials). The cell's parts are primitives only, so that contact is real and cheap:

* UR5 bodies placed on the DH frames of :func:`ur5_driver_sim.kinematics.link_frames`, one
  hinge per body about its z axis, capsule/cylinder shells, position servos, gravity
  compensation; no self-collision (contype 2 / conaffinity 1 never meet each other).
* Robotiq 2F-85 as two parallel slide fingers along tool0 x, kept symmetric by an equality
  (the real linkage does it), each driven by a force-limited position servo (the force limit
  is the grip force), with fingertip pads of the scenario's kind; a ``tcp`` site at the pad
  centre; a wrist camera.
* With ``calibration_board.enabled``, a ChArUco board on the bench (a visual box whose top
  face carries the printed pattern as a texture: :func:`board_texture_png`, handed to MuJoCo
  as an asset by :func:`compile_model`).
* The target rack: rows x columns round slots, each a ring of 12 boxes around the hole, with
  an optional 45 deg lead-in chamfer ring of inclined boxes, over a floor plate; occupied
  slots hold static vials. The pick-up rack is built the same way, holding the free vial.

A scene sample (:class:`SceneSample`) carries what changes per reset: the target rack's pose
and true height, its occupancy, the pick-up vial's place in its slot and the board's pose.
Every slot of the target rack carries a static vial geom; vacant ones are switched off (no
contacts, hidden), so :func:`apply_scene` can move to a new sample in place without
recompiling.

No rclpy; MuJoCo only to edit a compiled model in place (:func:`apply_scene`).
"""

import dataclasses
import math

import cv2
import mujoco
import numpy as np

from ur5_driver_sim import kinematics
from vial_common.transforms import matrix_from_rpy, quat_from_matrix

# Names the cell and the tests look up in the compiled model.
ARM_BODIES = ('shoulder_link', 'upper_arm_link', 'forearm_link', 'wrist_1_link',
              'wrist_2_link', 'wrist_3_link')
FLANGE_BODY = 'tool0'
FLANGE_SITE = 'flange'
TCP_SITE = 'tcp'
CAMERA = 'wrist_camera'
FINGER_BODIES = ('left_finger', 'right_finger')
FINGER_JOINTS = ('left_finger_joint', 'right_finger_joint')
FINGER_ACTUATORS = ('left_finger', 'right_finger')
PAD_GEOMS = ('left_pad', 'right_pad')
# DIGIT fingertips (gripper.fingertips: digit): one orthographic depth camera per pad, inside
# the fingertip, looking out through the gel along the grip axis (issue 4, DESIGN.md 5).
DIGIT_SENSORS = ('left', 'right')
DIGIT_CAMERAS = ('left_digit', 'right_digit')
# Image of a DIGIT stream (DESIGN.md 4: 320x240 rgb8) and the window of the gel it shows:
# 20 mm across the pad (tool y; TACTO config_digit.yml's gel width) by 15 mm along it (tool z),
# square 62.5 um pixels; the same window as ur5_driver_sim.digit_render's defaults. The
# DIGIT's own sensing field is about 19 x 16 mm (Lambeta et al., 2020).
DIGIT_IMAGE_SIZE = (320, 240)
DIGIT_WINDOW = (0.020, 0.015)
# Distance of the depth camera behind the gel surface [m]: TACTO config_digit.yml puts the
# camera 22 mm behind the gel (gel origin x 0.022 m). Orthographic, so only the near clip
# plane (visual.map.znear = camera.near, 10 mm) needs it: the gel surface lies beyond it.
DIGIT_CAMERA_STANDOFF = 0.022
VIAL_BODY = 'vial'
VIAL_GEOM = 'vial'
VIAL_JOINT = 'vial_joint'
TARGET_RACK_BODY = 'target_rack'
PICKUP_RACK_BODY = 'pickup_rack'
BENCH_BODY = 'bench'
BOARD_BODY = 'calibration_board'
BOARD_TEXTURE_FILE = 'calibration_board.png'   # the asset name compile_model hands MuJoCo
HOME_KEY = 'home'

# Contact bits. Robot (arm and gripper): type 2, affinity 1; static environment: type 1,
# affinity 6; the free vial: type 4, affinity 7. Robot-robot and static-static pairs never
# collide; everything else does.
_ROBOT_BITS = (2, 1)
_ENV_BITS = (1, 6)
_VIAL_BITS = (4, 7)

# A vacant slot's static vial: no contacts, and in a geom group no camera renders.
HIDDEN_GROUP = 5
# The rack's floor plate and frame reach this far below the bench top so that a rack-height
# error (scenario range: 3 std within 9 mm) is a pure lift of the rack body, never a gap.
_BELOW_BENCH = 0.010
# 12 boxes per ring (DESIGN.md 5: the geometry seen to behave like a real round slot).
_RING_BOXES = 12
# Gap kept between a filler post's corner and the slot opening it points at.
_POST_MARGIN = 0.0005

# Approximate UR5 link shapes in each link body's frame (the DH frame before the joint's
# rotation): (type, fromto or (pos, size)). Radii follow the UR5 housings (about 0.12 m
# across the base and shoulder, 0.09 m the upper arm, 0.075 m the forearm and wrists; UR5
# CB3 data sheet drawing), lengths follow the DH offsets: shoulder offset 0.13585 m and elbow
# offset 0.1197 m (ur_description ur5), whose difference 0.01615 plus the 0.093 m wrist
# offset is d4 = 0.10915.
_SHOULDER_OFFSET = 0.13585
_FOREARM_OFFSET = 0.13585 - 0.1197


def _link_shapes():
    a2, a3 = kinematics.DH_A[1], kinematics.DH_A[2]
    d1, d4, d5, d6 = (kinematics.DH_D[0], kinematics.DH_D[3], kinematics.DH_D[4],
                      kinematics.DH_D[5])
    so, fo = _SHOULDER_OFFSET, _FOREARM_OFFSET
    return {
        'shoulder_link': [('cylinder', (0, 0, 0.05, 0, 0, d1 + 0.03), 0.06)],
        'upper_arm_link': [('cylinder', (0, 0, -0.005, 0, 0, so + 0.055), 0.06),
                           ('capsule', (-0.06, 0, so, a2 + 0.06, 0, so), 0.045),
                           ('cylinder', (a2, 0, fo, a2, 0, so + 0.05), 0.05)],
        'forearm_link': [('capsule', (-0.05, 0, fo, a3 + 0.05, 0, fo), 0.038),
                         ('cylinder', (a3, 0, fo - 0.03, a3, 0, d4 - 0.045), 0.0375)],
        'wrist_1_link': [('cylinder', (0, 0.045, d4, 0, -0.045, d4), 0.0375)],
        'wrist_2_link': [('cylinder', (0, 0, 0.0, 0, 0, d5 - 0.04), 0.0375)],
        'wrist_3_link': [('cylinder', (0, -0.045, 0, 0, 0.04, 0), 0.0375),
                         ('cylinder', (0, 0, 0.0, 0, 0, d6 - 0.002), 0.0375)],
    }


@dataclasses.dataclass(frozen=True)
class SceneSample:
    """What a reset changes: the target rack and the vial's place at pick-up.

    Attributes:
        rack_xy: (x, y) of the target rack's top-face centre in base_link [m].
        rack_yaw: rotation of the rack about z [rad].
        rack_height: true height of the rack's top face above the bench [m].
        occupied: one bool per slot, row-major (index = row * columns + column).
        pickup_offset: (x, y) of the vial's axis from its pick-up slot centre, in the pick-up
            rack's frame [m].
        board_xy, board_yaw: the calibration board's centre on the bench [m] and its yaw
            [rad] (used only with ``calibration_board.enabled``).

    """

    rack_xy: tuple
    rack_yaw: float
    rack_height: float
    occupied: tuple
    pickup_offset: tuple = (0.0, 0.0)
    board_xy: tuple = (0.0, 0.0)
    board_yaw: float = 0.0


def nominal_scene(scenario):
    """Return the sample at the centre of the pose ranges, nominal height, every slot vacant."""
    t, b = scenario['target_rack'], scenario['calibration_board']
    return SceneSample(
        rack_xy=(float(np.mean(t['x_range'])), float(np.mean(t['y_range']))),
        rack_yaw=float(np.mean(t['yaw_range'])),
        rack_height=float(t['height']),
        occupied=(False,) * (t['rows'] * t['columns']),
        board_xy=(float(np.mean(b['x_range'])), float(np.mean(b['y_range']))),
        board_yaw=float(np.mean(b['yaw_range'])))


def yaw_transform(x, y, z, yaw):
    """Return the 4x4 pose translated by (x, y, z) and turned by ``yaw`` about z."""
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = ((c, -s), (s, c))
    T[:3, 3] = (x, y, z)
    return T


def rack_pose(scene):
    """Return the target rack frame (centre of its top face, z up) in base_link."""
    return yaw_transform(scene.rack_xy[0], scene.rack_xy[1], scene.rack_height, scene.rack_yaw)


def board_size(scenario):
    """Return the board's (width, height) [m]: the printed pattern and its white margin."""
    b = scenario['calibration_board']
    return tuple(n * b['square_length'] + 2.0 * b['margin'] for n in b['squares'])


def board_pose(scenario, scene):
    """Return the pattern's frame in base_link, as OpenCV's ChArUco board defines it.

    ``cv2.aruco.CharucoBoard``'s object points lie in the board's z = 0 plane, origin at the
    pattern's top-left corner (the first row and column of the image ``generateImage``
    draws), x along its columns, y down its rows, z into the board. MuJoCo maps the texture
    onto the box's top face with image rows along the body's -y, so that frame is the body
    frame moved to the pattern's corner and turned half a turn about x.
    """
    b = scenario['calibration_board']
    half = (b['squares'][0] * b['square_length'] / 2.0,
            b['squares'][1] * b['square_length'] / 2.0)
    body = yaw_transform(scene.board_xy[0], scene.board_xy[1], b['thickness'], scene.board_yaw)
    corner = np.eye(4)
    corner[:3, :3] = np.diag([1.0, -1.0, -1.0])
    corner[:3, 3] = (-half[0], half[1], 0.0)
    return body @ corner


def board_texture_png(scenario):
    """Return the board's printed face as PNG bytes (grey; pattern inside a white margin)."""
    b = scenario['calibration_board']
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b['dictionary']))
    board = cv2.aruco.CharucoBoard(tuple(b['squares']), b['square_length'],
                                   b['marker_length'], dictionary)
    ppm = b['texture_px_per_m']
    margin = int(round(b['margin'] * ppm))
    pattern = tuple(int(round(n * b['square_length'] * ppm)) for n in b['squares'])
    image = board.generateImage(pattern, marginSize=0, borderBits=1)
    image = cv2.copyMakeBorder(image, margin, margin, margin, margin, cv2.BORDER_CONSTANT,
                               value=255)
    ok, png = cv2.imencode('.png', image)
    if not ok:
        raise RuntimeError('could not encode the calibration board texture')
    return png.tobytes()


def model_assets(scenario):
    """Return the files :func:`build_mjcf`'s text names ({name: bytes}; maybe empty)."""
    if scenario['calibration_board']['enabled']:
        return {BOARD_TEXTURE_FILE: board_texture_png(scenario)}
    return {}


def compile_model(scenario, scene, camera_extrinsic=None):
    """Return the compiled MjModel of :func:`build_mjcf`, with its assets."""
    return mujoco.MjModel.from_xml_string(build_mjcf(scenario, scene, camera_extrinsic),
                                          model_assets(scenario))


def slot_offsets(rows, columns, pitch):
    """Return the (rows * columns, 2) slot centres in the rack frame, row-major [m].

    Rows run along the rack's y axis, columns along its x axis, centred on the origin.
    """
    r, c = np.meshgrid(np.arange(rows), np.arange(columns), indexing='ij')
    x = (c.ravel() - (columns - 1) / 2.0) * pitch
    y = (r.ravel() - (rows - 1) / 2.0) * pitch
    return np.stack([x, y], axis=1)


def pickup_pose(scenario):
    """Return the pick-up rack frame (centre of its top face, z up) in base_link."""
    p = scenario['pickup_rack']
    return yaw_transform(p['position'][0], p['position'][1], p['height'], p['yaw'])


def pickup_slot_offsets(scenario):
    """Return the pick-up rack's slot centres in its frame; slot 0 holds the free vial."""
    p = scenario['pickup_rack']
    return slot_offsets(1, p['columns'], p['pitch'])


def rpy_matrix(rpy):
    """Return the rotation Rz(yaw) Ry(pitch) Rx(roll) of ``rpy`` = (roll, pitch, yaw) [rad]."""
    return matrix_from_rpy(rpy)


def nominal_camera_extrinsic(scenario):
    """Return tool0 -> camera_color_optical_frame as calibrated (scenario camera mount)."""
    cam = scenario['camera']
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(cam['mount_rpy'])
    T[:3, 3] = cam['mount_xyz']
    return T


def tool_transform(scenario):
    """Return tool0 -> TCP (the pad centre; axes those of tool0)."""
    T = np.eye(4)
    T[:3, 3] = scenario['robot']['tcp_offset']
    return T


# Optical frame (z forward, x right, y down) -> MuJoCo camera frame (looks along -z, y up):
# a half turn about x.
OPTICAL_TO_MUJOCO = np.diag([1.0, -1.0, -1.0])


# --- XML helpers ------------------------------------------------------------------------------

def _f(value):
    """Format a number for MJCF: up to 10 significant digits, no trailing zeros."""
    value = float(value)
    if value == 0.0:
        return '0'
    return f'{value:.10g}'


def _v(values):
    return ' '.join(_f(x) for x in values)


def _quat(R):
    return _v(quat_from_matrix(np.asarray(R, dtype=float)))


def _yaw_quat(yaw):
    return _v((math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)))


class _Xml:
    """A tiny indenting writer: the model reads like a hand-written MJCF file."""

    def __init__(self):
        self.lines = []
        self.depth = 0

    def line(self, text):
        self.lines.append('  ' * self.depth + text)

    def open(self, text):
        self.line(f'<{text}>')
        self.depth += 1

    def close(self, tag):
        self.depth -= 1
        self.line(f'</{tag}>')

    def text(self):
        return '\n'.join(self.lines) + '\n'


# --- Racks ------------------------------------------------------------------------------------

def _ring(x, cx, cy, r_in, thickness, z0, z1, prefix):
    """Write 12 boxes forming a round hole of inradius ``r_in`` from z0 to z1 at (cx, cy)."""
    # Tangential half-width closes the ring at its outer radius; at the inner face the extra
    # width lies inside the neighbouring box, so the hole is exactly a 12-gon of inradius r_in.
    half_t = (r_in + thickness) * math.tan(math.pi / _RING_BOXES)
    zc, hz = (z0 + z1) / 2.0, (z1 - z0) / 2.0
    for k in range(_RING_BOXES):
        phi = 2.0 * math.pi * k / _RING_BOXES
        rc = r_in + thickness / 2.0
        pos = (cx + rc * math.cos(phi), cy + rc * math.sin(phi), zc)
        x.line(f'<geom class="rack" name="{prefix}_{k}" type="box" pos="{_v(pos)}" '
               f'size="{_v((thickness / 2.0, half_t, hz))}" quat="{_yaw_quat(phi)}"/>')


def _chamfer(x, cx, cy, r_in, chamfer, wall, prefix):
    """Write 12 inclined boxes whose inner faces form a 45 deg lead-in from r_in up to r_in+ch.

    In a slot's (radial, z) plane the face runs from (r_in, -ch) to (r_in + ch, 0); each box
    lies on the outer, lower side of it, inside the wall below and the rim ring around.
    """
    half_len = chamfer * math.sqrt(2.0) / 2.0
    half_thick = min(0.001, 0.9 * (wall - chamfer) / math.sqrt(2.0))
    half_t = 1.05 * (r_in + chamfer) * math.tan(math.pi / _RING_BOXES)
    for k in range(_RING_BOXES):
        phi = 2.0 * math.pi * k / _RING_BOXES
        radial = np.array([math.cos(phi), math.sin(phi), 0.0])
        tangent = np.array([-math.sin(phi), math.cos(phi), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        ex = (radial + up) / math.sqrt(2.0)     # along the face, outward and up
        ez = (up - radial) / math.sqrt(2.0)     # face normal, toward the hole and up
        mid = np.array([cx, cy, 0.0]) + (r_in + chamfer / 2.0) * radial - chamfer / 2.0 * up
        pos = mid - half_thick * ez
        R = np.stack([ex, tangent, ez], axis=1)
        x.line(f'<geom class="rack" name="{prefix}_{k}" type="box" pos="{_v(pos)}" '
               f'size="{_v((half_len, half_t, half_thick))}" quat="{_quat(R)}"/>')


def _rack_geoms(x, name, rows, columns, rack, chamfer, nominal_height, vial, occupied):
    """Write a rack's geoms in its body frame (origin at the top-face centre, z up)."""
    pitch, wall = rack['pitch'], rack['wall']
    r_in = rack['slot_diameter'] / 2.0
    depth = nominal_height - rack['plate_thickness']
    bottom = -(nominal_height + _BELOW_BENCH)
    half_x = columns * pitch / 2.0
    half_y = rows * pitch / 2.0
    border = rack['border']
    # Floor plate under the whole rack, from below the bench top up to the slot floor; 0.1 mm
    # inside the frame's outer faces so that no two faces are coplanar (no z-fighting).
    plate = (half_x + border - 1e-4, half_y + border - 1e-4, (-depth - bottom) / 2.0)
    x.line(f'<geom class="rack_floor" name="{name}_floor" type="box" '
           f'pos="{_v((0, 0, (bottom - depth) / 2.0))}" size="{_v(plate)}"/>')
    # Frame around the slot grid, up to the top face. It reaches into the outer rings as far
    # as it can without touching a slot opening, which closes most of the gap between them.
    r_open = (r_in + chamfer) / math.cos(math.pi / _RING_BOXES)
    inset = max(0.0, pitch / 2.0 - r_open - _POST_MARGIN)
    zc, hz = bottom / 2.0, -bottom / 2.0
    if border > 0.0:
        wide = (border + inset) / 2.0
        for i, (px, py, sx, sy) in enumerate((
                (0.0, half_y + border / 2.0 - inset / 2.0, half_x + border, wide),
                (0.0, -half_y - border / 2.0 + inset / 2.0, half_x + border, wide),
                (half_x + border / 2.0 - inset / 2.0, 0.0, wide, half_y - inset),
                (-half_x - border / 2.0 + inset / 2.0, 0.0, wide, half_y - inset))):
            x.line(f'<geom class="rack" name="{name}_frame_{i}" type="box" '
                   f'pos="{_v((px, py, zc))}" size="{_v((sx, sy, hz))}"/>')
    offsets = slot_offsets(rows, columns, pitch)
    for i, (cx, cy) in enumerate(offsets):
        prefix = f'{name}_slot{i}'
        if chamfer > 0.0:
            _ring(x, cx, cy, r_in, wall, -depth, -chamfer, prefix + '_wall')
            _ring(x, cx, cy, r_in + chamfer, wall - chamfer, -chamfer, 0.0, prefix + '_rim')
            _chamfer(x, cx, cy, r_in, chamfer, wall, prefix + '_chamfer')
        else:
            _ring(x, cx, cy, r_in, wall, -depth, 0.0, prefix + '_wall')
    # Posts filling the gaps where four rings meet (and where two meet the frame), so the top
    # face is solid between slots; each post's corners stop short of the slot openings.
    # Two squares per gap: one along the grid, its corners toward the four slot centres, and
    # one turned by 45 deg, its corners toward where two rings touch; both are sized so that
    # the point nearest a slot stays _POST_MARGIN outside the slot's opening.
    reach = pitch / math.sqrt(2.0) - r_open - _POST_MARGIN   # centre to nearest-slot margin
    half_post = reach / math.sqrt(2.0)      # the square's corner lies on the diagonal
    half_turned = reach                     # the turned square's side faces the diagonal
    if half_post > 0.0005:
        for j in range(rows + 1):
            for i in range(columns + 1):
                px, py = i * pitch - half_x, j * pitch - half_y
                pos = _v((px, py, -depth / 2.0))
                x.line(f'<geom class="rack" name="{name}_post_{j}_{i}" type="box" '
                       f'pos="{pos}" size="{_v((half_post, half_post, depth / 2.0))}"/>')
                if i in (0, columns) or j in (0, rows):
                    continue    # on the frame, a turned post would poke out of the rack
                x.line(f'<geom class="rack" name="{name}_post45_{j}_{i}" type="box" '
                       f'pos="{pos}" size="{_v((half_turned, half_turned, depth / 2.0))}" '
                       f'quat="{_yaw_quat(math.pi / 4.0)}"/>')
    # A static vial in every slot; vacant ones are switched off (see apply_scene).
    radius, height = vial['diameter'] / 2.0, vial['height']
    for i, (cx, cy) in enumerate(offsets):
        on = occupied[i]
        pos = (cx, cy, -depth + height / 2.0)
        extra = '' if on else (f' contype="0" conaffinity="0" group="{HIDDEN_GROUP}" '
                               f'rgba="0 0 0 0"')
        x.line(f'<geom class="static_vial" name="{name}_vial{i}" pos="{_v(pos)}" '
               f'size="{_v((radius, height / 2.0))}"{extra}/>')


# --- The model --------------------------------------------------------------------------------

def _arm(x, scenario):
    """Write the UR5 chain from the DH frames, ending in the tool0 body (left open)."""
    robot = scenario['robot']
    frames = kinematics.link_frames(np.zeros(6))
    shapes = _link_shapes()
    for j, name in enumerate(ARM_BODIES):
        # Link j + 1 turns with joint j + 1 about the z axis of DH frame j; in its parent's
        # frame it sits where DH frame j sits in frame j - 1 (all at q = 0).
        rel = frames[0] if j == 0 else np.linalg.inv(frames[j - 1]) @ frames[j]
        mass = robot['link_masses'][j]
        geoms = shapes[name]
        com = np.mean([np.add(g[1][:3], g[1][3:]) / 2.0 for g in geoms], axis=0)
        # A solid-cylinder inertia of the link's longest shell, isotropic enough for the
        # servo's dynamics; ur_description gives the masses, not shapes we use.
        length = max(np.linalg.norm(np.subtract(g[1][3:], g[1][:3])) for g in geoms)
        radius = max(g[2] for g in geoms)
        i_perp = mass * (3.0 * radius ** 2 + length ** 2) / 12.0
        i_ax = mass * radius ** 2 / 2.0
        x.open(f'body name="{name}" pos="{_v(rel[:3, 3])}" quat="{_quat(rel[:3, :3])}" '
               f'gravcomp="1"')
        x.line(f'<inertial pos="{_v(com)}" mass="{_f(mass)}" '
               f'diaginertia="{_v((max(i_perp, i_ax), max(i_perp, i_ax), max(i_perp, i_ax)))}"/>')
        x.line(f'<joint name="{kinematics.JOINT_NAMES[j]}" class="arm" '
               f'armature="{_f(robot["armature"][j])}" '
               f'damping="{_f(robot["joint_damping"][j])}"/>')
        for kind, fromto, r in geoms:
            x.line(f'<geom class="robot" type="{kind}" fromto="{_v(fromto)}" size="{_f(r)}"/>')
    rel = np.linalg.inv(frames[5]) @ frames[6]
    x.open(f'body name="{FLANGE_BODY}" pos="{_v(rel[:3, 3])}" quat="{_quat(rel[:3, :3])}" '
           f'gravcomp="1"')


def _gripper(x, scenario, camera_extrinsic):
    """Write the 2F-85 and the camera into the open tool0 body."""
    g = scenario['gripper']
    tip = g['fingertip_kinds'][g['fingertips']]
    tcp = np.asarray(scenario['robot']['tcp_offset'], dtype=float)
    pad_t, pad_w, pad_h = tip['pad_size']
    body_mass = g['mass'] - 2.0 * g['finger_mass']
    # Coupling and housing (Robotiq 2F-85 drawing: about 75 mm round coupling, a housing about
    # 90 x 50 mm, fingers from about 100 mm below the flange).
    housing_end = tcp[2] - pad_h / 2.0 - 0.040
    x.line(f'<site name="{FLANGE_SITE}" group="4" size="0.005"/>')
    x.line(f'<site name="{TCP_SITE}" pos="{_v(tcp)}" group="4" size="0.003"/>')
    x.line(f'<inertial pos="{_v((0, 0, housing_end / 2.0))}" mass="{_f(body_mass)}" '
           f'diaginertia="{_v((1.5e-3, 1.5e-3, 0.8e-3))}"/>')
    x.line('<geom class="robot" name="coupling" type="cylinder" '
           'fromto="0 0 0 0 0 0.011" size="0.0375"/>')
    x.line('<geom class="robot" name="housing" type="box" '
           f'pos="{_v((0, 0, (0.011 + housing_end) / 2.0))}" '
           f'size="{_v((0.045, 0.025, (housing_end - 0.011) / 2.0))}"/>')
    stroke_half = g['stroke'][1] / 2.0
    for side, sign in (('left', 1.0), ('right', -1.0)):
        # Finger body origin on the tool axis at the TCP; its joint value is the distance of
        # its pad face from the axis, so the opening width is the sum of both.
        x.open(f'body name="{side}_finger" pos="{_v(tcp)}" gravcomp="1"')
        x.line(f'<inertial pos="{_v((sign * (pad_t + 0.004), 0, -0.02))}" '
               f'mass="{_f(g["finger_mass"])}" diaginertia="2e-5 2e-5 5e-6"/>')
        x.line(f'<joint name="{side}_finger_joint" type="slide" axis="{_v((sign, 0, 0))}" '
               f'range="0 {_f(stroke_half)}" armature="0.01" damping="1" limited="true"/>')
        shear = float(tip['shear_stiffness'])
        if shear > 0.0:
            # The gel's shear along the finger: the pad on a spring (the DIGIT camera stays in
            # the finger, so a vial carried by the sheared gel moves in its image).
            x.open(f'body name="{side}_gel"')
            x.line('<inertial pos="0 0 0" mass="0.002" diaginertia="1e-7 1e-7 1e-7"/>')
            x.line(f'<joint name="{side}_gel_shear" type="slide" axis="0 0 1" '
                   f'stiffness="{_f(shear)}" damping="{_f(tip["shear_damping"])}" '
                   'armature="0.01" range="-0.002 0.002" limited="true"/>')
        x.line(f'<geom class="pad" name="{side}_pad" type="box" '
               f'pos="{_v((sign * pad_t / 2.0, 0, 0))}" '
               f'size="{_v((pad_t / 2.0, pad_w / 2.0, pad_h / 2.0))}"/>')
        if shear > 0.0:
            x.close('body')
        # Backing plate behind the pad, then the finger link up into the housing. The link
        # starts above the pad's top edge: with the pad flush with a seated vial's top it
        # clears the neighbouring vials.
        x.line(f'<geom class="robot" type="box" '
               f'pos="{_v((sign * (pad_t + 0.002), 0, 0))}" '
               f'size="{_v((0.002, pad_w / 2.0, pad_h / 2.0))}"/>')
        link_top = housing_end - tcp[2] - 0.005
        link_bottom = -pad_h / 2.0
        x.line(f'<geom class="robot" type="box" '
               f'pos="{_v((sign * (pad_t + 0.004), 0, (link_top + link_bottom) / 2.0))}" '
               f'size="{_v((0.004, 0.011, (link_bottom - link_top) / 2.0))}"/>')
        if g['fingertips'] == 'digit':
            _digit_camera(x, side, sign, scenario)
        x.close('body')
    # Wrist camera: MuJoCo cameras look along -z with +y up, the optical frame along +z with
    # y down, hence the half turn about x. Intrinsics exactly those of the scenario.
    cam = scenario['camera']
    R = camera_extrinsic[:3, :3] @ OPTICAL_TO_MUJOCO
    pp = ((cam['width'] - 1) / 2.0 - cam['cx'], (cam['height'] - 1) / 2.0 - cam['cy'])
    # The sensor size only scales focal length to metres; 1 um pixels keep numbers tame.
    sensor = (cam['width'] * 1e-6, cam['height'] * 1e-6)
    x.line(f'<camera name="{CAMERA}" pos="{_v(camera_extrinsic[:3, 3])}" quat="{_quat(R)}" '
           f'resolution="{cam["width"]} {cam["height"]}" '
           f'focalpixel="{_v((cam["fx"], cam["fy"]))}" principalpixel="{_v(pp)}" '
           f'sensorsize="{_v(sensor)}"/>')
    # D415 housing (99 x 23 x 20 mm, Intel D400 datasheet) just behind the lens.
    body = camera_extrinsic[:3, :3] @ np.array([0.0, 0.0, -0.012]) + camera_extrinsic[:3, 3]
    x.line(f'<geom class="visual" type="box" pos="{_v(body)}" '
           f'quat="{_quat(camera_extrinsic[:3, :3])}" size="0.0495 0.0115 0.01" '
           f'rgba="0.2 0.2 0.22 1"/>')


def digit_camera_rotation(sign):
    """Return the DIGIT depth camera's axes in its finger's frame (= tool0 axes), 3x3.

    ``sign`` is +1 for the left finger (at +x of tool0), -1 for the right. The camera looks
    along -sign x (out through the gel, towards the other finger); the image's up (camera +y)
    is -z of tool0 (towards the flange), so image rows run along tool +z and image columns
    along -sign y: each sensor sees the vial as a camera looking out of its own pad does, the
    two images mirrored.
    """
    z_cam = np.array([sign, 0.0, 0.0])
    y_cam = np.array([0.0, 0.0, -1.0])
    return np.stack([np.cross(y_cam, z_cam), y_cam, z_cam], axis=1)


def _digit_camera(x, side, sign, scenario):
    """Write the depth camera of one DIGIT pad into the open finger body."""
    near = scenario['camera']['near']
    if DIGIT_CAMERA_STANDOFF <= near:
        raise ValueError(f'camera.near ({near:g} m) must stay below the DIGIT camera standoff '
                         f'({DIGIT_CAMERA_STANDOFF:g} m), or the gel surface is clipped')
    width, height = DIGIT_IMAGE_SIZE
    # The pad face (the gel's rest surface) is the finger frame's x = 0 plane.
    x.line(f'<camera name="{side}_digit" pos="{_v((sign * DIGIT_CAMERA_STANDOFF, 0, 0))}" '
           f'quat="{_quat(digit_camera_rotation(sign))}" projection="orthographic" '
           f'fovy="{_f(DIGIT_WINDOW[1])}" resolution="{width} {height}"/>')


def build_mjcf(scenario, scene, camera_extrinsic=None):
    """Return the MJCF text of the whole cell.

    Args:
        scenario: a validated scenario dict (:func:`ur5_driver_sim.scenario.load_scenario`).
        scene: the :class:`SceneSample` to build with (see also :func:`apply_scene`).
        camera_extrinsic: tool0 -> camera_color_optical_frame as the camera truly sits
            (nominal plus hand-eye error); default the nominal one.

    """
    if camera_extrinsic is None:
        camera_extrinsic = nominal_camera_extrinsic(scenario)
    camera_extrinsic = np.asarray(camera_extrinsic, dtype=float)
    phys, robot, grip = scenario['physics'], scenario['robot'], scenario['gripper']
    vial, bench, cam = scenario['vial'], scenario['bench'], scenario['camera']
    target, pickup = scenario['target_rack'], scenario['pickup_rack']
    tip = grip['fingertip_kinds'][grip['fingertips']]
    x = _Xml()
    x.open('mujoco model="vial_insertion_cell"')
    x.line('<compiler angle="radian" autolimits="true"/>')
    x.open(f'option timestep="{_f(phys["timestep"])}" integrator="{phys["integrator"]}" '
           f'cone="{phys["cone"]}" impratio="{_f(phys["impratio"])}" '
           f'iterations="{phys["iterations"]}" noslip_iterations="{phys["noslip_iterations"]}"')
    x.line(f'<flag multiccd="{"enable" if phys["multiccd"] else "disable"}"/>')
    x.close('option')
    # map znear/zfar are fractions of the model extent: an extent of 1 m makes them metres.
    x.line('<statistic extent="1" center="-0.35 -0.1 0.2"/>')
    x.open('visual')
    x.line(f'<global offwidth="{cam["width"]}" offheight="{cam["height"]}"/>')
    x.line(f'<map znear="{_f(cam["near"])}" zfar="{_f(cam["far"])}"/>')
    x.line('<quality shadowsize="0"/>')
    x.line('<headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0 0 0"/>')
    x.close('visual')

    x.open('default')
    x.open('default class="arm"')
    x.line(f'<joint axis="0 0 1" range="{_f(-2 * math.pi)} {_f(2 * math.pi)}" limited="true"/>')
    x.close('default')
    x.open('default class="visual"')
    x.line('<geom contype="0" conaffinity="0" group="2" mass="0"/>')
    x.close('default')
    x.open('default class="collision"')
    x.line('<geom group="3" mass="0"/>')
    x.open('default class="robot"')
    x.line(f'<geom contype="{_ROBOT_BITS[0]}" conaffinity="{_ROBOT_BITS[1]}" '
           f'rgba="0.62 0.66 0.7 1"/>')
    x.close('default')
    x.open('default class="pad"')
    x.line(f'<geom contype="{_ROBOT_BITS[0]}" conaffinity="{_ROBOT_BITS[1]}" condim="4" '
           f'priority="1" friction="{_v(tip["friction"])}" solref="{_v(tip["solref"])}" '
           f'solimp="{_v(tip["solimp"])}" rgba="{_v(tip["rgba"])}"/>')
    x.close('default')
    x.open('default class="env"')
    x.line(f'<geom contype="{_ENV_BITS[0]}" conaffinity="{_ENV_BITS[1]}" '
           f'solref="{_v(vial["solref"])}" solimp="{_v(vial["solimp"])}"/>')
    x.open('default class="rack"')
    x.line(f'<geom type="box" friction="{_f(target["friction"])} 0.005 0.0001" '
           f'rgba="{_v(target["rgba"])}"/>')
    x.open('default class="rack_floor"')
    x.line(f'<geom rgba="{_v(target["floor_rgba"])}"/>')
    x.close('default')
    x.close('default')
    x.open('default class="static_vial"')
    x.line(f'<geom type="cylinder" friction="{_v(vial["friction"])}" '
           f'rgba="{_v(vial["rgba"])}"/>')
    x.close('default')
    x.close('default')
    x.open('default class="glass"')
    x.line(f'<geom contype="{_VIAL_BITS[0]}" conaffinity="{_VIAL_BITS[1]}" type="cylinder" '
           f'condim="4" friction="{_v(vial["friction"])}" solref="{_v(vial["solref"])}" '
           f'solimp="{_v(vial["solimp"])}" rgba="{_v(vial["rgba"])}"/>')
    x.close('default')
    x.close('default')
    x.close('default')

    x.open('asset')
    x.line('<texture name="bench" type="2d" builtin="flat" width="64" height="64" '
           'rgb1="0.55 0.45 0.35" mark="random" markrgb="0.5 0.42 0.33" random="0.1"/>')
    x.line('<material name="bench" texture="bench" texrepeat="8 8"/>')
    board = scenario['calibration_board']
    if board['enabled']:
        # Mapped once over the box's top face (texrepeat 1 1, not uniform): see board_pose.
        x.line(f'<texture name="{BOARD_BODY}" type="2d" file="{BOARD_TEXTURE_FILE}"/>')
        x.line(f'<material name="{BOARD_BODY}" texture="{BOARD_BODY}" texrepeat="1 1" '
               'texuniform="false" specular="0" shininess="0"/>')
    x.close('asset')

    x.open('worldbody')
    x.line('<light name="top" directional="true" pos="0 0 3" dir="0 0 -1" '
           'diffuse="0.6 0.6 0.6" castshadow="false"/>')
    x.line('<light name="side" directional="true" pos="1 1 2" dir="-0.4 -0.4 -1" '
           'diffuse="0.2 0.2 0.2" castshadow="false"/>')
    # Bench, its top the z = 0 plane of base_link.
    x.open(f'body name="{BENCH_BODY}"')
    top = (bench['size'][0] / 2.0, bench['size'][1] / 2.0, bench['thickness'] / 2.0)
    x.line(f'<geom class="env" name="bench_top" type="box" material="bench" '
           f'friction="{_f(bench["friction"])} 0.005 0.0001" '
           f'pos="{_v((bench["centre"][0], bench["centre"][1], -bench["thickness"] / 2.0))}" '
           f'size="{_v(top)}"/>')
    x.close('body')
    # Robot base (static): the 0.15 m mounting disc and the joint-1 housing up to 5 cm.
    x.line('<geom class="robot" name="base" type="cylinder" fromto="0 0 0 0 0 0.05" '
           'size="0.075"/>')
    _arm(x, scenario)
    _gripper(x, scenario, camera_extrinsic)
    x.close('body')   # tool0
    for _ in ARM_BODIES:
        x.close('body')

    # Target rack: body frame at its top-face centre, lifted to the true height.
    T = rack_pose(scene)
    x.open(f'body name="{TARGET_RACK_BODY}" pos="{_v(T[:3, 3])}" '
           f'quat="{_yaw_quat(scene.rack_yaw)}"')
    _rack_geoms(x, 'target', target['rows'], target['columns'], target, target['chamfer'],
                target['height'], vial, scene.occupied)
    x.close('body')
    if board['enabled']:
        # A visual geom only: the routine looks at the board and never touches it.
        w, h = board_size(scenario)
        x.open(f'body name="{BOARD_BODY}" '
               f'pos="{_v((scene.board_xy[0], scene.board_xy[1], board["thickness"]))}" '
               f'quat="{_yaw_quat(scene.board_yaw)}"')
        x.line(f'<geom class="visual" name="{BOARD_BODY}" type="box" material="{BOARD_BODY}" '
               f'pos="{_v((0, 0, -board["thickness"] / 2.0))}" '
               f'size="{_v((w / 2.0, h / 2.0, board["thickness"] / 2.0))}"/>')
        x.close('body')
    # Pick-up rack: slot 0 is the free vial's, the others hold static vials.
    P = pickup_pose(scenario)
    x.open(f'body name="{PICKUP_RACK_BODY}" pos="{_v(P[:3, 3])}" '
           f'quat="{_yaw_quat(pickup["yaw"])}"')
    _rack_geoms(x, 'pickup', 1, pickup['columns'], pickup, 0.0, pickup['height'], vial,
                [i > 0 for i in range(pickup['columns'])])
    x.close('body')
    # The free vial, its body frame at the centre of its bottom face.
    vial_pos = vial_start_position(scenario, scene)
    x.open(f'body name="{VIAL_BODY}" pos="{_v(vial_pos)}"')
    x.line(f'<freejoint name="{VIAL_JOINT}"/>')
    x.line(f'<geom class="glass" name="{VIAL_GEOM}" pos="{_v((0, 0, vial["height"] / 2.0))}" '
           f'size="{_v((vial["diameter"] / 2.0, vial["height"] / 2.0))}" '
           f'mass="{_f(vial["mass"])}"/>')
    x.close('body')
    x.close('worldbody')

    x.open('equality')
    # The 2F-85 linkage moves both fingers together: it also centres a grasped object.
    x.line(f'<joint joint1="{FINGER_JOINTS[0]}" joint2="{FINGER_JOINTS[1]}" '
           'polycoef="0 1 0 0 0" solref="0.004 1" solimp="0.95 0.99 0.001"/>')
    x.close('equality')

    x.open('actuator')
    for j, joint in enumerate(kinematics.JOINT_NAMES):
        tau = robot['torque_limits'][j]
        x.line(f'<position name="{joint}" joint="{joint}" kp="{_f(robot["servo_kp"][j])}" '
               f'kv="{_f(robot["servo_kv"][j])}" forcerange="{_f(-tau)} {_f(tau)}"/>')
    force = min(grip['force_default'], tip['max_force'])
    for name, joint in zip(FINGER_ACTUATORS, FINGER_JOINTS):
        x.line(f'<position name="{name}" joint="{joint}" kp="{_f(grip["finger_kp"])}" '
               f'kv="{_f(grip["finger_kv"])}" forcerange="{_f(-force)} {_f(force)}"/>')
    x.close('actuator')

    x.open('sensor')
    # What a wrist F/T sensor at the flange would read (gripper weight included); the cell's
    # external_wrench() is the contact-only, payload-compensated counterpart.
    x.line(f'<force name="flange_force" site="{FLANGE_SITE}"/>')
    x.line(f'<torque name="flange_torque" site="{FLANGE_SITE}"/>')
    x.close('sensor')

    x.open('keyframe')
    home = list(robot['home_joint_positions'])
    qpos = home + [stroke_half_of(scenario)] * 2 + list(vial_pos) + [1, 0, 0, 0]
    ctrl = home + [stroke_half_of(scenario)] * 2
    x.line(f'<key name="{HOME_KEY}" qpos="{_v(qpos)}" ctrl="{_v(ctrl)}"/>')
    x.close('keyframe')
    x.close('mujoco')
    return x.text()


def stroke_half_of(scenario):
    """Return the finger joint value of the fully open gripper [m]."""
    return scenario['gripper']['stroke'][1] / 2.0


def vial_start_position(scenario, scene):
    """Return the free vial's bottom-face centre resting in pick-up slot 0, in base_link."""
    P = pickup_pose(scenario)
    slot = pickup_slot_offsets(scenario)[0]
    floor = -(scenario['pickup_rack']['height'] - scenario['pickup_rack']['plate_thickness'])
    local = np.array([slot[0] + scene.pickup_offset[0], slot[1] + scene.pickup_offset[1],
                      floor, 1.0])
    return (P @ local)[:3]


def apply_scene(model, scenario, scene):
    """Move a compiled cell model to a new scene sample in place (rack pose, occupancy).

    ``model`` must come from :func:`build_mjcf` of the same scenario. The free vial's start
    is data, not model: the caller sets its qpos (:func:`vial_start_position`). Call
    ``mj_forward`` afterwards.
    """
    rack = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, TARGET_RACK_BODY)
    model.body_pos[rack] = rack_pose(scene)[:3, 3]
    model.body_quat[rack] = (math.cos(scene.rack_yaw / 2.0), 0.0, 0.0,
                             math.sin(scene.rack_yaw / 2.0))
    rgba = scenario['vial']['rgba']
    for i, on in enumerate(scene.occupied):
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f'target_vial{i}')
        model.geom_contype[gid] = _ENV_BITS[0] if on else 0
        model.geom_conaffinity[gid] = _ENV_BITS[1] if on else 0
        model.geom_group[gid] = 3 if on else HIDDEN_GROUP
        model.geom_rgba[gid] = rgba if on else (0.0, 0.0, 0.0, 0.0)
    if scenario['calibration_board']['enabled']:
        board = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BOARD_BODY)
        model.body_pos[board] = (scene.board_xy[0], scene.board_xy[1],
                                 scenario['calibration_board']['thickness'])
        model.body_quat[board] = (math.cos(scene.board_yaw / 2.0), 0.0, 0.0,
                                  math.sin(scene.board_yaw / 2.0))
