"""The cell's MJCF: every variant compiles and steps cleanly; geometry matches its sources."""

import glob
import math
import os
import re

# Offscreen rendering needs a headless GL before mujoco is imported (callers may set it).
os.environ.setdefault('MUJOCO_GL', 'egl')

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ur5_driver_sim import cell_model  # noqa: E402
from ur5_driver_sim import kinematics  # noqa: E402
from ur5_driver_sim.cell import Cell  # noqa: E402
from ur5_driver_sim.resources import share_directory  # noqa: E402
from ur5_driver_sim.scenario import load_scenario  # noqa: E402

SCENARIO_FILES = sorted(glob.glob(str(share_directory() / 'config' / 'scenarios' / '*.yaml')))

# Harder or different cells are parameter changes (DESIGN.md 5): each must build and run.
VARIANTS = {
    'digit': {'gripper.fingertips': 'digit'},
    'sharp_rim': {'target_rack.chamfer': 0.0},
    'single_slot': {'target_rack.rows': 1, 'target_rack.columns': 1,
                    'target_rack.occupied_fraction': 0.0},
    'crowded': {'target_rack.rows': 6, 'target_rack.columns': 8,
                'target_rack.occupied_fraction': 0.9},
    'one_pickup_slot': {'pickup_rack.columns': 1},
    'offset_camera': {'camera.fx': 600.0, 'camera.fy': 610.0, 'camera.cx': 330.0,
                      'camera.cy': 236.0},
}


def _params():
    params = [pytest.param(path, None, id=os.path.basename(path)) for path in SCENARIO_FILES]
    params += [pytest.param('reference', o, id=name) for name, o in VARIANTS.items()]
    return params


def _warnings(data):
    return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning)
            if w.number}


def _compile(scenario, scene=None, extrinsic=None):
    scene = scene or cell_model.nominal_scene(scenario)
    xml = cell_model.build_mjcf(scenario, scene, extrinsic)
    model = cell_model.compile_model(scenario, scene, extrinsic)
    return xml, model, mujoco.MjData(model)


def test_reference_is_among_the_scenario_files():
    assert any(p.endswith('reference.yaml') for p in SCENARIO_FILES)


@pytest.mark.parametrize('name, overrides', _params())
def test_variant_compiles_and_steps_one_second_without_warnings(name, overrides):
    s = load_scenario(name, overrides)
    _, model, data = _compile(s)
    mujoco.mj_resetDataKeyframe(model, data, model.key(cell_model.HOME_KEY).id)
    mujoco.mj_step(model, data, nstep=int(round(1.0 / model.opt.timestep)))
    assert _warnings(data) == {}
    # The same through the cell, after a seeded reset (a random rack pose and occupancy).
    cell = Cell(s, render=False)
    cell.reset(3)
    for _ in range(int(round(1.0 / cell.control_dt))):
        cell.control_step()
    assert _warnings(cell.data) == {}
    assert cell.truth()['vial_state'] == 'at_pickup'
    # The servo holds the arm at home (gravity compensated): well under a milliradian.
    home = np.asarray(s['robot']['home_joint_positions'])
    assert np.max(np.abs(cell.joint_positions() - home)) < 1e-3


def test_sections_follow_menagerie_order_and_angles_are_radians():
    xml, _, _ = _compile(load_scenario('reference'))
    assert '<compiler angle="radian"' in xml
    order = ['compiler', 'option', 'default', 'asset', 'worldbody', 'actuator', 'sensor',
             'keyframe']
    top = [t for t in re.findall(r'^  <(\w+)', xml, flags=re.M)]
    positions = [top.index(tag) for tag in order]
    assert positions == sorted(positions), top


def test_joint_names_and_classes():
    _, model, _ = _compile(load_scenario('reference'))
    names = [model.joint(i).name for i in range(model.njnt)]
    assert names[:6] == list(kinematics.JOINT_NAMES)
    assert model.nu == 8
    for j in kinematics.JOINT_NAMES:
        assert model.actuator(j).trnid[0] == model.joint(j).id
    # Visual geoms never collide; collision geoms live in group 3.
    visual = model.geom_group == 2
    assert np.all(model.geom_contype[visual] == 0) and np.all(model.geom_conaffinity[visual] == 0)


def test_robot_never_collides_with_itself():
    s = load_scenario('reference')
    _, model, _ = _compile(s)
    robot_bodies = {model.body(n).id for n in cell_model.ARM_BODIES + cell_model.FINGER_BODIES
                    + (cell_model.FLANGE_BODY,)} | {0}
    robot = [g for g in range(model.ngeom)
             if model.geom_bodyid[g] in robot_bodies and model.geom_contype[g] == 2]
    assert len(robot) > 10
    for a in robot:
        for b in robot:
            assert not (model.geom_contype[a] & model.geom_conaffinity[b]), (a, b)


@pytest.mark.parametrize('seed', range(6))
def test_tcp_site_and_link_frames_match_kinematics(seed):
    s = load_scenario('reference')
    _, model, data = _compile(s)
    rng = np.random.default_rng(seed)
    q = (np.asarray(s['robot']['home_joint_positions']) if seed == 0
         else rng.uniform(-math.pi, math.pi, 6))
    qadr = [model.jnt_qposadr[model.joint(n).id] for n in kinematics.JOINT_NAMES]
    data.qpos[qadr] = q
    mujoco.mj_kinematics(model, data)
    tool = cell_model.tool_transform(s)
    expected = kinematics.forward(q, tool)
    site = model.site(cell_model.TCP_SITE).id
    assert np.allclose(data.site_xpos[site], expected[:3, 3], atol=1e-6, rtol=0.0)
    assert np.allclose(data.site_xmat[site].reshape(3, 3), expected[:3, :3], atol=1e-6)
    flange = model.body(cell_model.FLANGE_BODY).id
    assert np.allclose(data.xpos[flange], kinematics.forward(q)[:3, 3], atol=1e-6, rtol=0.0)
    # Each link body sits on the DH frame its joint turns about.
    frames = kinematics.link_frames(q)
    for j, name in enumerate(cell_model.ARM_BODIES):
        body = model.body(name).id
        assert np.allclose(data.xpos[body], frames[j][:3, 3], atol=1e-6, rtol=0.0)
        assert np.allclose(data.xmat[body].reshape(3, 3)[:, 2], frames[j][:3, 2], atol=1e-6)


def test_camera_intrinsics_match_the_scenario():
    for overrides in ({}, VARIANTS['offset_camera']):
        s = load_scenario('reference', overrides)
        cam = s['camera']
        _, model, _ = _compile(s)
        c = model.camera(cell_model.CAMERA).id
        fovy = math.degrees(2.0 * math.atan(cam['height'] / 2.0 / cam['fy']))
        # MuJoCo derives fovy from the float32 sensor size: 1e-5 deg is its rounding.
        assert model.cam_fovy[c] == pytest.approx(fovy, abs=1e-5)
        resolution = model.cam_resolution[c]
        assert tuple(resolution) == (cam['width'], cam['height'])
        focal_px = model.cam_intrinsic[c, :2] / model.cam_sensorsize[c] * resolution
        assert focal_px == pytest.approx([cam['fx'], cam['fy']], rel=1e-6)
        assert model.vis.global_.offwidth == cam['width']
        assert model.vis.global_.offheight == cam['height']


def _marker_image(scenario, point_optical):
    """Render the wrist camera at home with a bright sphere at a point of the optical frame."""
    extrinsic = cell_model.nominal_camera_extrinsic(scenario)
    q = np.asarray(scenario['robot']['home_joint_positions'])
    camera = kinematics.forward(q) @ extrinsic
    point = camera[:3, :3] @ point_optical + camera[:3, 3]
    xml, _, _ = _compile(scenario, extrinsic=extrinsic)
    marker = (f'<geom name="marker" type="sphere" size="0.0015" pos="{point[0]} {point[1]} '
              f'{point[2]}" rgba="1 0 0 1" contype="0" conaffinity="0" group="0"/>')
    xml = xml.replace('</worldbody>', marker + '\n  </worldbody>')
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(cell_model.HOME_KEY).id)
    mujoco.mj_forward(model, data)
    # The MuJoCo camera is the optical frame turned by pi about x.
    cam = model.camera(cell_model.CAMERA).id
    R = data.cam_xmat[cam].reshape(3, 3) @ cell_model.OPTICAL_TO_MUJOCO
    assert np.allclose(R, camera[:3, :3], atol=1e-9)
    assert np.allclose(data.cam_xpos[cam], camera[:3, 3], atol=1e-9)
    option = mujoco.MjvOption()
    option.geomgroup[:] = (1, 0, 0, 0, 0, 0)      # the marker only
    with mujoco.Renderer(model, scenario['camera']['height'],
                         scenario['camera']['width']) as renderer:
        renderer.update_scene(data, camera=cell_model.CAMERA, scene_option=option)
        return renderer.render()


@pytest.mark.parametrize('overrides', [{}, VARIANTS['offset_camera']], ids=['d415', 'offset'])
def test_rendered_projection_matches_intrinsics(overrides):
    s = load_scenario('reference', overrides)
    cam = s['camera']
    point = np.array([0.03, -0.02, 0.40])
    image = _marker_image(s, point)
    red = (image[..., 0] > 100) & (image[..., 1] < 60)
    ys, xs = np.nonzero(red)
    assert len(xs) > 10
    u, v = xs.mean(), ys.mean()
    # Pixel centres at integers (OpenCV): the sphere's centroid within 0.3 px of the model.
    assert u == pytest.approx(cam['cx'] + cam['fx'] * point[0] / point[2], abs=0.3)
    assert v == pytest.approx(cam['cy'] + cam['fy'] * point[1] / point[2], abs=0.3)


def _ray_depth(model, data, xy, top):
    """Depth below the rack top at which a vertical ray at world ``xy`` first hits a rack geom."""
    geomid = np.zeros(1, dtype=np.int32)
    groups = np.array([0, 0, 0, 1, 0, 0], dtype=np.uint8)
    start = np.array([xy[0], xy[1], top + 0.05])
    dist = mujoco.mj_ray(model, data, start, np.array([0.0, 0.0, -1.0]), groups, 1, -1, geomid)
    return dist - 0.05


@pytest.mark.parametrize('chamfer', [0.0, 0.00075, 0.0015])
def test_slot_is_an_open_hole_with_its_rim_and_lead_in(chamfer):
    s = load_scenario('reference', {'target_rack.chamfer': chamfer})
    t = s['target_rack']
    scene = cell_model.SceneSample(rack_xy=(-0.5, -0.1), rack_yaw=0.3, rack_height=0.021,
                                   occupied=(False,) * (t['rows'] * t['columns']))
    _, model, data = _compile(s, scene)
    mujoco.mj_forward(model, data)
    T = cell_model.rack_pose(scene)
    centre = cell_model.slot_offsets(t['rows'], t['columns'], t['pitch'])[9]
    depth = t['height'] - t['plate_thickness']
    r_in = t['slot_diameter'] / 2.0
    for angle in np.linspace(0.0, 2.0 * math.pi, 7, endpoint=False):
        direction = np.array([math.cos(angle), math.sin(angle)])

        def at(r):
            local = np.append(centre + r * direction, [0.0, 1.0])
            return _ray_depth(model, data, (T @ local)[:2], scene.rack_height)

        assert at(0.0) == pytest.approx(depth, abs=1e-6)           # open down to the floor
        assert at(r_in - 2e-4) == pytest.approx(depth, abs=1e-6)   # a radians-for-degrees
        assert at(r_in + chamfer + 5e-4) == pytest.approx(0.0, abs=1e-6)   # bug closes it
        assert at(t['pitch'] / 2.0 - 5e-4) == pytest.approx(0.0, abs=1e-6)  # solid between
    if chamfer > 0.0:
        # The lead-in: a 45 deg face, half its height down at half its width, where a facet
        # of the 12 faces the axis (the ring's boxes sit at multiples of 30 deg).
        for k in range(0, 12, 5):
            direction = np.array([math.cos(k * math.pi / 6.0), math.sin(k * math.pi / 6.0)])
            local = np.append(centre + (r_in + chamfer / 2.0) * direction, [0.0, 1.0])
            mid = _ray_depth(model, data, (T @ local)[:2], scene.rack_height)
            assert mid == pytest.approx(chamfer / 2.0, abs=0.05 * chamfer)


def test_apply_scene_equals_building_with_that_scene():
    s = load_scenario('reference')
    t = s['target_rack']
    n = t['rows'] * t['columns']
    scene = cell_model.SceneSample(rack_xy=(-0.45, -0.2), rack_yaw=-0.6, rack_height=0.0215,
                                   occupied=tuple(i % 3 == 1 for i in range(n)),
                                   pickup_offset=(0.001, -0.0005))
    _, built, d_built = _compile(s, scene)
    _, moved, d_moved = _compile(s)
    cell_model.apply_scene(moved, s, scene)
    mujoco.mj_forward(built, d_built)
    mujoco.mj_forward(moved, d_moved)
    rack = built.geom_bodyid == built.body(cell_model.TARGET_RACK_BODY).id
    assert np.allclose(d_built.geom_xpos[rack], d_moved.geom_xpos[rack], atol=1e-9)
    assert np.allclose(d_built.geom_xmat[rack], d_moved.geom_xmat[rack], atol=1e-9)
    for field in ('geom_contype', 'geom_conaffinity', 'geom_group', 'geom_rgba'):
        assert np.array_equal(getattr(built, field), getattr(moved, field)), field
    # The built model starts its vial where the sample says; the cell sets it as data.
    vial = built.body(cell_model.VIAL_BODY).id
    assert np.allclose(d_built.xpos[vial], cell_model.vial_start_position(s, scene), atol=1e-9)
