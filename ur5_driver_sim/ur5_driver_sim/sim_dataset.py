"""sim_dataset: render wrist-camera scenes of the simulated cell with their ground truth.

For perception training and evaluation (vial_perception's ``build_dataset`` and
``evaluate_detector`` read what this writes): straight from :class:`~ur5_driver_sim.cell.Cell`,
no ROS graph, no dynamics. Scene ``k`` of a run uses the seed ``seed + k`` for everything it
draws, so a scene is reproducible on its own and two runs with disjoint seed ranges share no
scene (hold-out sets stay held out).

Per scene:

* ``Cell.reset(seed)``: the target rack's random pose (scenario ``target_rack.x_range``,
  ``y_range``, ``yaw_range``), occupancy and true height, as a trial would get them;
* lighting drawn at random (:func:`random_lighting`): the two directional lights' diffuse
  level and direction, their ambient term, and the headlight;
* a camera pose (:func:`random_camera_pose`): with probability ``--home-fraction`` near the
  home view (the camera 0.50-0.56 m over the rack top, within 3 cm of the home position),
  otherwise looking at a random point of the rack from a height drawn uniformly in
  ``--height-range`` over the rack top; tilted from straight down by up to ``--tilt-max``
  degrees in a random direction and turned about the vertical by up to ``--yaw-max``.
  The arm's joints are set by ``kinematics.inverse_nearest`` (nearest the home
  configuration) and ``mj_forward``: the arm is posed, not simulated;
* in a share ``--vial-removed-fraction`` of the scenes the free vial is taken out of the
  pick-up rack (as after the pick), so that rack's empty slot is seen too: a vacant slot
  that is NOT the target rack's;
* ``<name>.png``: the RGB image the bridge would publish; ``<name>.json``: the truth
  (:func:`scene_truth`): intrinsics, the TRUE camera pose (with the campaign's hand-eye
  error) and the NOMINAL one (tool0 pose times the calibrated extrinsic, what a detector
  knows), the TCP pose, each slot's centre in base_link and its pixel (projected with the
  true pose), its image radius and occupancy, the rack pose, height and seed, the lighting.

Pose-matrix convention: 4 x 4 row-major lists, frame ``camera_color_optical_frame`` (z
forward, x right, y down) in ``base_link``.

No rclpy.
"""

import argparse
import json
import math
import os
import pathlib
import sys
import time

import cv2
import mujoco
import numpy as np
import yaml

from ur5_driver_sim import cell_model
from ur5_driver_sim import kinematics
from ur5_driver_sim.cell import Cell
from ur5_driver_sim.scenario import load_scenario, ScenarioError
from vial_common.transforms import invert_transform

FORMAT = 'ur5_driver_sim.sim_scene'
VERSION = 1

# The optical frame of the home view: z down, image x along base +y, image y along base +x
# (the reference scenario's home: tool x along base y, camera axes those of tool0).
HOME_OPTICAL = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# [m] The home view's camera height over the rack top is about 0.54 m (TCP 0.45 m over the
# bench, camera 0.19 m above the TCP, rack top 0.02 m): this band counts as home.
HOME_HEIGHT_RANGE = (0.50, 0.56)
HOME_JITTER = 0.03   # [m] lateral jitter of a home-like camera position

# Lighting ranges (a lab under ceiling lights and a window; the reference model's values
# lie inside): diffuse level of the top and side lights, their ambient, and the headlight.
TOP_DIFFUSE = (0.30, 0.85)
SIDE_DIFFUSE = (0.0, 0.40)
LIGHT_AMBIENT = (0.0, 0.15)
HEADLIGHT_AMBIENT = (0.20, 0.45)
HEADLIGHT_DIFFUSE = (0.20, 0.55)
TOP_TILT_MAX = math.radians(30.0)      # top light within 30 deg of straight down
SIDE_ELEVATION = (math.radians(35.0), math.radians(75.0))
COLOUR_TINT = 0.08                     # per-channel relative tint of a light (warm/cold)
_MAX_POSE_TRIES = 50
# Where a removed free vial is put: under the bench top, out of every view.
_VIAL_AWAY = (-0.35, -0.10, -0.5)


def _rotation_about(axis, angle):
    """Return the rotation matrix of ``angle`` [rad] about the unit ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                  [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def random_lighting(rng):
    """Return a dict of light settings drawn from ``rng`` (see the module's ranges)."""
    def tinted(level):
        return (level * (1.0 + rng.uniform(-COLOUR_TINT, COLOUR_TINT, 3))).clip(0.0, 1.0)

    tilt = rng.uniform(0.0, TOP_TILT_MAX)
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    top_dir = (math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth),
               -math.cos(tilt))
    elevation = rng.uniform(*SIDE_ELEVATION)
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    side_dir = (math.cos(elevation) * math.cos(azimuth),
                math.cos(elevation) * math.sin(azimuth), -math.sin(elevation))
    return dict(
        diffuse=[tinted(rng.uniform(*TOP_DIFFUSE)).tolist(),
                 tinted(rng.uniform(*SIDE_DIFFUSE)).tolist()],
        ambient=[[float(rng.uniform(*LIGHT_AMBIENT))] * 3 for _ in range(2)],
        direction=[list(top_dir), list(side_dir)],
        headlight_ambient=[float(rng.uniform(*HEADLIGHT_AMBIENT))] * 3,
        headlight_diffuse=[float(rng.uniform(*HEADLIGHT_DIFFUSE))] * 3)


def apply_lighting(model, lighting):
    """Set the model's first two lights and its headlight to ``lighting`` (in place)."""
    n = min(2, model.nlight)
    for i in range(n):
        model.light_diffuse[i] = lighting['diffuse'][i]
        model.light_ambient[i] = lighting['ambient'][i]
        direction = np.asarray(lighting['direction'][i], dtype=float)
        model.light_dir[i] = direction / np.linalg.norm(direction)
    model.vis.headlight.ambient[:] = lighting['headlight_ambient']
    model.vis.headlight.diffuse[:] = lighting['headlight_diffuse']


def random_camera_pose(rng, truth, home_camera, home_fraction=0.4, height_range=(0.18, 0.56),
                       tilt_max=math.radians(20.0), yaw_max=math.radians(20.0)):
    """Return a 4x4 camera (optical frame) pose in base_link for one scene.

    Args:
        rng: ``numpy.random.Generator``.
        truth: the cell's truth after the reset (rack pose, slot centres, rack height).
        home_camera: 4x4 camera pose of the home view.
        home_fraction: share of home-like views.
        height_range: camera height over the rack top of the other views [m].
        tilt_max: largest angle of the optical axis from straight down [rad].
        yaw_max: largest turn of the view about the vertical [rad].

    Returns:
        (4x4 pose, dict of what was drawn: kind, height, tilt, yaw).

    """
    rack_z = float(truth['rack_height'])
    yaw = rng.uniform(-yaw_max, yaw_max)
    tilt = rng.uniform(0.0, tilt_max)
    azimuth = rng.uniform(0.0, 2.0 * math.pi)
    R = _rotation_about((math.cos(azimuth), math.sin(azimuth), 0.0), tilt) \
        @ _rotation_about((0.0, 0.0, 1.0), yaw) @ HOME_OPTICAL
    axis = R[:, 2]   # optical axis, pointing down (its z is -cos tilt)
    if rng.uniform() < home_fraction:
        kind = 'home'
        height = rng.uniform(*HOME_HEIGHT_RANGE)
        position = home_camera[:3, 3].copy()
        position[:2] += rng.uniform(-HOME_JITTER, HOME_JITTER, 2)
        position[2] = rack_z + height
    else:
        kind = 'look_at'
        height = rng.uniform(*height_range)
        centres = np.asarray(truth['slot_centres'], dtype=float)
        low, high = centres[:, :2].min(axis=0), centres[:, :2].max(axis=0)
        aim = np.append(rng.uniform(low, high), rack_z)
        position = aim - (height / -axis[2]) * axis
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = position
    return T, dict(kind=kind, height=float(height), tilt_deg=math.degrees(tilt),
                   yaw_deg=math.degrees(yaw))


def pose_arm(cell, flange_pose):
    """Set the arm's joints to reach ``flange_pose`` (tool0) and run mj_forward.

    Returns:
        True when the pose is reachable (IK found, nearest the home configuration).

    """
    home = np.asarray(cell.scenario['robot']['home_joint_positions'], dtype=float)
    q = kinematics.inverse_nearest(flange_pose, home)
    if q is None:
        return False
    m = cell.model
    for name, value in zip(kinematics.JOINT_NAMES, q):
        joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        cell.data.qpos[m.jnt_qposadr[joint]] = value
    cell.data.qvel[:] = 0.0
    mujoco.mj_forward(cell.model, cell.data)
    return True


def remove_free_vial(cell):
    """Put the free vial under the bench (its pick-up slot then shows empty)."""
    m = cell.model
    joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, cell_model.VIAL_JOINT)
    adr = m.jnt_qposadr[joint]
    cell.data.qpos[adr:adr + 3] = _VIAL_AWAY
    cell.data.qpos[adr + 3:adr + 7] = (1.0, 0.0, 0.0, 0.0)


def project(points, K, T_base_camera):
    """Return (N, 2) pixels and (N,) depths of base_link points seen from ``T_base_camera``."""
    cam = (np.asarray(points, dtype=float) - T_base_camera[:3, 3]) @ T_base_camera[:3, :3]
    depth = cam[:, 2]
    pix = cam @ K.T
    return pix[:, :2] / depth[:, None], depth


def intrinsic_matrix(k):
    """Return the 3x3 K of ``Cell.camera_intrinsics()``."""
    return np.array([[k['fx'], 0.0, k['cx']], [0.0, k['fy'], k['cy']], [0.0, 0.0, 1.0]])


def scene_truth(cell, name, lighting, view):
    """Return the JSON-ready truth of the scene the cell shows now (see the module docstring)."""
    truth = cell.truth()
    k = cell.camera_intrinsics()
    K = intrinsic_matrix(k)
    camera_true = cell.camera_pose(true=True)
    camera_nominal = cell.camera_pose(true=False)
    centres = np.asarray(truth['slot_centres'], dtype=float)
    pixels, depth = project(centres, K, camera_true)
    radius = 0.5 * truth['slot_diameter'] * k['fx'] / depth
    inside = (depth > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= k['width'] - 1) \
        & (pixels[:, 1] >= 0) & (pixels[:, 1] <= k['height'] - 1)
    slots = []
    for i in range(len(centres)):
        slots.append(dict(
            index=i, position=centres[i].tolist(), pixel=pixels[i].tolist(),
            radius_px=float(radius[i]), depth=float(depth[i]),
            occupied=bool(truth['slot_occupied'][i]), in_image=bool(inside[i])))
    return dict(
        format=FORMAT, version=VERSION, name=name, image=name + '.png',
        seed=int(truth['seed']),
        camera=dict(width=k['width'], height=k['height'], fx=k['fx'], fy=k['fy'],
                    cx=k['cx'], cy=k['cy'], K=K.tolist(),
                    frame_id='camera_color_optical_frame'),
        camera_pose_true=camera_true.tolist(),
        camera_pose_nominal=camera_nominal.tolist(),
        tool0_pose=cell.flange_pose().tolist(),
        tcp_pose=cell.tcp_pose().tolist(),
        extrinsic_nominal=cell.nominal_camera_extrinsic().tolist(),
        tcp_offset=cell.tool_transform()[:3, 3].tolist(),
        rack=dict(name=cell_model.TARGET_RACK_BODY, seed=int(truth['seed']),
                  pose=np.asarray(truth['rack_pose']).tolist(),
                  yaw=float(math.atan2(truth['rack_pose'][1][0], truth['rack_pose'][0][0])),
                  rows=truth['rows'], columns=truth['columns'], pitch=truth['pitch'],
                  slot_diameter=truth['slot_diameter'], height=truth['rack_height'],
                  height_nominal=truth['rack_height_nominal']),
        slots=slots, view=view, lighting=lighting,
        joint_positions=cell.joint_positions().tolist())


def render_scene(cell, seed, home_camera, options):
    """Reset ``cell`` to ``seed``, draw light and view, pose the arm; return (rgb, truth)."""
    rng = np.random.default_rng([int(seed), 0x5ce4e])
    truth = cell.reset(seed)
    # Some scenes after the pick: the pick-up rack's free slot is empty, so a dataset also
    # shows vacant slots that are not the target rack's.
    vial_removed = bool(rng.uniform() < options.get('vial_removed_fraction', 0.0))
    if vial_removed:
        remove_free_vial(cell)
    lighting = random_lighting(rng)
    apply_lighting(cell.model, lighting)
    X_inv = invert_transform(cell.nominal_camera_extrinsic())
    for _ in range(_MAX_POSE_TRIES):
        camera, view = random_camera_pose(
            rng, truth, home_camera, options['home_fraction'], options['height_range'],
            math.radians(options['tilt_max']), math.radians(options['yaw_max']))
        if pose_arm(cell, camera @ X_inv):
            break
    else:
        raise RuntimeError(f'scene {seed}: no reachable camera pose in {_MAX_POSE_TRIES} tries')
    rgb = cell.render_camera()
    view['free_vial'] = 'removed' if vial_removed else 'at_pickup'
    return rgb, scene_truth(cell, f'scene_{seed:08d}', lighting, view)


def _parse_overrides(items):
    overrides = {}
    for item in items or ():
        key, sep, value = item.partition('=')
        if not sep or not key:
            raise ValueError(f'--set expects key=value, got {item!r}')
        overrides[key.strip()] = value
    return overrides


def main(argv=None):
    """Render the scenes; returns the process exit code."""
    parser = argparse.ArgumentParser(
        description='Render wrist-camera scenes of the simulated cell with their ground truth '
                    '(PNG + JSON per scene) for perception training and evaluation.')
    parser.add_argument('--scenes', type=int, default=100, help='number of scenes')
    parser.add_argument('--seed', type=int, default=0,
                        help='seed of the first scene; scene k uses seed + k')
    parser.add_argument('--output', required=True, help='folder to write the scenes into')
    parser.add_argument('--scenario', default='reference', help='scenario name or YAML path')
    parser.add_argument('--set', action='append', metavar='KEY=VALUE', default=[],
                        help='override a scenario value (dotted key), repeatable')
    parser.add_argument('--home-fraction', type=float, default=0.4,
                        help='share of home-like views (default 0.4)')
    parser.add_argument('--height-range', type=float, nargs=2, default=(0.18, 0.56),
                        metavar=('LOW', 'HIGH'),
                        help='camera height over the rack top of the other views [m]')
    parser.add_argument('--tilt-max', type=float, default=20.0,
                        help='largest tilt of the optical axis from straight down [deg]')
    parser.add_argument('--yaw-max', type=float, default=20.0,
                        help='largest turn of the view about the vertical [deg]')
    parser.add_argument('--vial-removed-fraction', type=float, default=0.3,
                        help='share of scenes with the free vial taken out of the pick-up '
                             'rack (default 0.3)')
    parser.add_argument('--quiet', action='store_true', help='no progress lines')
    args = parser.parse_args(argv)
    if args.scenes < 0:
        parser.error('--scenes must be >= 0')
    if not (0.0 <= args.home_fraction <= 1.0 and 0.0 <= args.vial_removed_fraction <= 1.0):
        parser.error('--home-fraction and --vial-removed-fraction must be in [0, 1]')
    low, high = args.height_range
    if not 0.05 <= low <= high:
        parser.error('--height-range needs 0.05 <= LOW <= HIGH')
    if not (0.0 <= args.tilt_max < 60.0 and 0.0 <= args.yaw_max <= 180.0):
        parser.error('--tilt-max must be in [0, 60) and --yaw-max in [0, 180] degrees')
    try:
        scenario = load_scenario(args.scenario, _parse_overrides(args.set))
    except (ScenarioError, ValueError) as e:
        print(f'sim_dataset: {e}', file=sys.stderr)
        return 2
    out = pathlib.Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    options = dict(home_fraction=args.home_fraction, height_range=(low, high),
                   tilt_max=args.tilt_max, yaw_max=args.yaw_max,
                   vial_removed_fraction=args.vial_removed_fraction)
    cell = Cell(scenario)
    try:
        home_camera = cell.camera_pose(true=False)
        manifest = dict(format=FORMAT + '_set', version=VERSION, scenario=args.scenario,
                        overrides=args.set, first_seed=args.seed, scenes=args.scenes,
                        options=dict(options, height_range=list(options['height_range'])),
                        hand_eye_seed=int(scenario['errors']['seed']))
        start = time.monotonic()
        for k in range(args.scenes):
            seed = args.seed + k
            rgb, truth = render_scene(cell, seed, home_camera, options)
            name = truth['name']
            # Written to temporary names and renamed: a reader never sees half a scene.
            png_tmp = out / f'.{name}.tmp.png'
            if not cv2.imwrite(str(png_tmp), np.ascontiguousarray(rgb[:, :, ::-1])):
                raise RuntimeError(f'cannot write {png_tmp}')
            os.replace(png_tmp, out / f'{name}.png')
            json_tmp = out / f'.{name}.json.tmp'
            json_tmp.write_text(json.dumps(truth, indent=1), encoding='utf-8')
            os.replace(json_tmp, out / f'{name}.json')
            if not args.quiet and ((k + 1) % 50 == 0 or k + 1 == args.scenes):
                rate = (k + 1) / max(1e-9, time.monotonic() - start)
                print(f'sim_dataset: {k + 1}/{args.scenes} scenes ({rate:.1f}/s)', flush=True)
        (out / f'manifest_{args.seed}.yaml').write_text(
            yaml.safe_dump(manifest, sort_keys=False), encoding='utf-8')
    finally:
        cell.close()
    return 0


if __name__ == '__main__':
    sys.exit(main())
