"""The simulated vial-insertion cell: MuJoCo physics behind a small, ROS-free API.

:class:`Cell` owns one compiled model of the cell (:mod:`ur5_driver_sim.cell_model`) and
steps it one control period (the UR's 8 ms) at a time, a whole number of physics steps per
period. The ROS node (``ur5_bridge``) drives it: servo targets for the six arm joints, gripper
commands, a reset per trial; it reads the joint state, the TCP pose, the true external wrench,
the wrist camera image, and the ground truth of the scene.

Errors that belong to the scene are applied here: the target rack's random pose, occupancy and
height error per reset, the vial's place in its pick-up slot per reset, and the hand-eye
calibration error of the camera, drawn once from the campaign seed (``errors.seed``). The
arm's repeatability and the force estimate's offset and noise belong to the robot's controller
and are applied by the bridge (``arm_controller``, ``wrench_model``).

No rclpy.
"""

import math
import time

import mujoco
import numpy as np

from ur5_driver_sim import cell_model
from ur5_driver_sim import kinematics
from ur5_driver_sim.digit_render import DigitRenderer, upsample_bilinear
from vial_common.transforms import invert_transform, matrix_from_rotation_vector

# The calibration board's generator: numpy's SeedSequence of (seed, this) is a stream
# independent of the rack's (seed alone).
_BOARD_STREAM = 0xB0A4D

VIAL_STATES = ('at_pickup', 'in_grasp', 'in_slot', 'partial', 'on_rack', 'fallen')

# A vial counts as seated when its bottom is within this of the slot floor (a vial leaning on
# the wall of a 17 mm hole lifts its bottom centre by under 1 mm) and it stands within this
# tilt of vertical (the hole's clearance allows about 0.12 rad).
_SEATED_HEIGHT = 0.003
_SEATED_TILT = 0.2
# Below the top face by more than this, a vial over a hole is partly in the slot.
_PARTIAL_DEPTH = 0.001
# A vial still in the fingers counts as fully inside a slot (the paper's success: "fully
# inserted into the rack before being released") when it stands upright within the hole's
# clearance with its bottom this far below the top face: past the lead-in (at most 1 mm) and
# the depth a vial jammed on the rim's edge reaches (a few mm), and above the orchestrator's
# descent depth (10 mm), so that a held vial need not touch the floor.
_INSERTED_DEPTH = 0.005
# Finger speed under which a finger counts as stopped [m/s].
_FINGER_STILL = 0.002

# The DIGIT depth images are rendered this many times smaller than the 320x240 frame, and
# shaded at that size before the shading is upsampled bilinearly (digit_render): 125 um
# pixels, against a vial's contact band 5-8 mm wide and the gel's own 0.25 mm blur, keep the
# band's place and shape (tests/test_digit_cell.py: R^2 0.9997 over -6..+6 mm, tilt within
# 1 deg, the same as at 62.5 or 250 um). Measured here with both pads pressed and moving, the
# two sensors' frames together: 7.3 ms at full size, 4.2 ms at half, 2.3 ms at a quarter
# (Mesa's software EGL, loaded host); half keeps finer contact detail than a quarter.
DIGIT_DEPTH_DOWNSAMPLE = 2
# The DIGIT depth renderer's own GL context is made with these visual.quality settings (the
# wrist camera's keeps the model's). MuJoCo draws primitives as meshes built at context
# creation: with the default 28 slices a 15 mm vial's facets lie up to 47 um inside its
# surface and are 1.7 mm wide, as large as the indentation's detail; 128 slices lie within
# 2.3 um (0.35 grey levels of shading; the band's edge moves by 5 um). Stacks and quads only
# subdivide flat or straight faces of cylinders and boxes, the shapes that can touch a pad
# (glass, rack boxes, vials), so 1 of each draws them exactly for half the render time. No
# multisampling: a depth image is read, not shown (measured here, 160x120: 1.25 ms a frame
# with 256 slices, 16 stacks and 4 samples; 0.47 ms like this).
_DIGIT_GL_QUALITY = dict(numslices=128, numstacks=1, numquads=1, offsamples=0)
# Geom types the DIGIT depth render draws (MuJoCo primitives; the cell has no meshes).
_PRIMITIVES = frozenset(int(t) for t in (
    mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID, mujoco.mjtGeom.mjGEOM_CYLINDER,
    mujoco.mjtGeom.mjGEOM_BOX))
_OPAQUE = np.ones(4, dtype=np.float32)
# A pad's depth image is rendered again only when what touches it changed, or moved relative
# to its camera by more than this since the last render: 0.5 um, or 3e-5 rad (0.45 um over
# the 15 mm window). Either changes the indentation by at most about 1 um, 0.15 grey levels
# of shading (digit_render's 1.5e5 levels/m), a fiftieth of the pixel noise; a held vial
# moves far less than that from frame to frame, one that slips or turns far more.
_DIGIT_STILL_M = 0.5e-6
_DIGIT_STILL_RAD = 3e-5


def _pose(pos, mat):
    T = np.eye(4)
    T[:3, :3] = np.asarray(mat).reshape(3, 3)
    T[:3, 3] = pos
    return T


def sample_scene(scenario, seed):
    """Return the :class:`~ur5_driver_sim.cell_model.SceneSample` of a reset seed.

    One generator seeded with ``seed`` draws, in this order: rack x, y, yaw (uniform in their
    ranges), the occupied slots (a uniform subset of round(occupied_fraction * N) slots, at
    most N - 1), the rack height error (Gaussian), and the vial's place in its pick-up slot
    (uniform on the disc of radius errors.pickup_offset_max). Same seed, same scene, bit for
    bit. The calibration board's centre and yaw (uniform in their ranges) come from a second
    generator of the same seed, so that the rack scenes of a seed are the same with the board
    or without it.
    """
    t, e = scenario['target_rack'], scenario['errors']
    rng = np.random.default_rng(seed)
    x = float(rng.uniform(*t['x_range']))
    y = float(rng.uniform(*t['y_range']))
    yaw = float(rng.uniform(*t['yaw_range']))
    n = t['rows'] * t['columns']
    count = min(int(round(t['occupied_fraction'] * n)), n - 1)
    occupied = np.zeros(n, dtype=bool)
    occupied[rng.choice(n, size=count, replace=False)] = True
    height_error = float(rng.normal(0.0, e['rack_height_std']))
    radius = e['pickup_offset_max'] * math.sqrt(float(rng.uniform()))
    angle = float(rng.uniform(0.0, 2.0 * math.pi))
    b = scenario['calibration_board']
    board_rng = np.random.default_rng([seed, _BOARD_STREAM])
    board_xy = (float(board_rng.uniform(*b['x_range'])), float(board_rng.uniform(*b['y_range'])))
    board_yaw = float(board_rng.uniform(*b['yaw_range']))
    return cell_model.SceneSample(
        rack_xy=(x, y), rack_yaw=yaw, rack_height=t['height'] + height_error,
        occupied=tuple(bool(o) for o in occupied),
        pickup_offset=(radius * math.cos(angle), radius * math.sin(angle)),
        board_xy=board_xy, board_yaw=board_yaw)


def hand_eye_error(scenario):
    """Return the 4x4 hand-eye calibration error (in the optical frame) of the campaign seed.

    Translation and rotation vector are Gaussian per axis with the scenario's standard
    deviations, drawn from ``errors.seed`` alone: one calibration per campaign.
    """
    e = scenario['errors']
    rng = np.random.default_rng(e['seed'])
    translation = rng.normal(0.0, e['hand_eye_translation_std'], 3)
    rotation = rng.normal(0.0, e['hand_eye_rotation_std'], 3)
    E = np.eye(4)
    E[:3, :3] = matrix_from_rotation_vector(rotation)
    E[:3, 3] = translation
    return E, rotation


class _DigitSensors:
    """The DIGIT fingertips: a depth camera in each pad and a TACTO-style shader per sensor.

    Each pad's depth camera (``cell_model.DIGIT_CAMERAS``: orthographic, 22 mm behind the gel
    surface, looking out through the gel) renders only the geoms in contact with that pad,
    drawn as opaque primitives: a geom that touches no pad cannot be inside the gel, and one
    that does is exactly what presses it. The indentation ``depth_gap`` of a pixel is how far
    the nearest such surface lies inside the gel's rest surface (the pad face), clipped at 0
    (and at the gel's thickness); outside the pad face it is 0. A pad that touches nothing
    is not rendered at all (its indentation is 0 everywhere), one whose contact has not moved
    keeps its last depth image, and the pads that need one are rendered side by side in one
    pass of their own GL context, read back at once.
    """

    def __init__(self, cell, downsample=DIGIT_DEPTH_DOWNSAMPLE):
        m = cell.model
        width, height = cell_model.DIGIT_IMAGE_SIZE
        downsample = int(downsample)
        if downsample < 1 or width % downsample or height % downsample:
            raise ValueError(f'DIGIT depth downsample must divide {width}x{height}, '
                             f'got {downsample}')
        if getattr(mujoco, 'GLContext', None) is None:
            raise RuntimeError('no OpenGL for the DIGIT depth cameras: set MUJOCO_GL (egl)')
        # The model and data, not the cell: no reference cycle, so the GL context is freed
        # in order (close, or __del__) whenever the cell goes.
        self._model, self._data = cell.model, cell.data
        self._pads = tuple(int(g) for g in cell._pad_geoms)
        self.downsample = downsample
        self._w, self._h = width // downsample, height // downsample
        count = len(cell_model.DIGIT_SENSORS)
        self._gl = None
        self._context = None
        # The GL context takes visual.quality and the offscreen buffer's size from the model
        # when it is made: set for this one only, then put back.
        quality, offscreen = m.vis.quality, m.vis.global_
        saved = {key: int(getattr(quality, key)) for key in _DIGIT_GL_QUALITY}
        saved_size = (int(offscreen.offwidth), int(offscreen.offheight))
        try:
            for key, value in _DIGIT_GL_QUALITY.items():
                setattr(quality, key, value)
            offscreen.offwidth, offscreen.offheight = count * self._w, self._h
            self._gl = mujoco.GLContext(count * self._w, self._h)
            self._gl.make_current()
            self._context = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
        finally:
            for key, value in saved.items():
                setattr(quality, key, value)
            offscreen.offwidth, offscreen.offheight = saved_size
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(m, maxgeom=64)
        # Segment colours: no lighting to compute, and only the depth is read.
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        # Read-back buffers by width: one pad's, or several side by side (C-contiguous, as
        # mjr_readPixels needs).
        self._buffers = {}
        extent = float(m.stat.extent)
        self._near = float(m.vis.map.znear) * extent
        self._far = float(m.vis.map.zfar) * extent
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cameras = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, n)
                         for n in cell_model.DIGIT_CAMERAS]
        if min(self._cameras) < 0:
            raise RuntimeError('cell model lacks the DIGIT cameras')
        tip = cell._tip
        self._thickness, pad_w, pad_h = (float(v) for v in tip['pad_size'])
        window_w, window_h = cell_model.DIGIT_WINDOW
        # Pixels of the window that lie on the pad face (all of them unless a scenario makes
        # the pad smaller than the window).
        x = (np.arange(self._w) + 0.5) * (window_w / self._w) - window_w / 2.0
        y = (np.arange(self._h) + 0.5) * (window_h / self._h) - window_h / 2.0
        on_pad = (np.abs(y)[:, None] <= pad_h / 2.0) & (np.abs(x)[None, :] <= pad_w / 2.0)
        self._off_pad = None if on_pad.all() else ~on_pad
        self.shaders = {name: DigitRenderer(width, height, seed=None, pad_width_m=window_w,
                                            pad_height_m=window_h)
                        for name in cell_model.DIGIT_SENSORS}
        # (geoms, their positions and rotations in the camera frame, the indentation) of
        # each sensor's last depth render.
        self._last = [None] * count
        self.stats = dict(frames=0, depth_renders=0, depth_seconds=0.0, shading_seconds=0.0)

    def reseed(self, seed):
        """Restart each sensor's pixel noise from the reset seed (same seed, same frames)."""
        for k, shader in enumerate(self.shaders.values()):
            shader.reseed([int(seed), k, 0xD161])
        self._last = [None] * len(self._last)

    def _touching(self, pad):
        """Return the primitive geoms in contact with ``pad`` now (sorted, unique)."""
        m, d = self._model, self._data
        n = d.ncon
        if n == 0:
            return []
        pairs = d.contact.geom[:n]
        other = np.concatenate([pairs[pairs[:, 0] == pad, 1], pairs[pairs[:, 1] == pad, 0]])
        return [int(g) for g in np.unique(other) if int(m.geom_type[g]) in _PRIMITIVES]

    def depth_gaps(self):
        """Return each sensor's indentation [m], or None where nothing touches its pad.

        A list in ``cell_model.DIGIT_SENSORS`` order; each float32, read-only, at the depth
        cameras' resolution, (240, 320) / ``downsample``.
        """
        m, d = self._model, self._data
        gaps, todo = [], []
        for k, cam in enumerate(self._cameras):
            geoms = self._touching(self._pads[k])
            if not geoms:
                self._last[k] = None
                gaps.append(None)
                continue
            R = d.cam_xmat[cam].reshape(3, 3)
            pos = (d.geom_xpos[geoms] - d.cam_xpos[cam]) @ R
            rot = np.einsum('ji,njk->nik', R, d.geom_xmat[geoms].reshape(-1, 3, 3))
            last = self._last[k]
            if last is not None and last[0] == geoms and \
                    np.max(np.abs(pos - last[1])) <= _DIGIT_STILL_M and \
                    np.max(np.abs(rot - last[2])) <= _DIGIT_STILL_RAD:
                gaps.append(last[3])
                continue
            gaps.append(None)
            todo.append((k, geoms, pos, rot))
        if not todo:
            return gaps
        # Each pad that needs one gets its depth image in its own viewport, side by side; one
        # read brings them all back (the read waits for the software rasteriser: once).
        self._gl.make_current()
        scene = self._scene
        for k, geoms, _, _ in todo:
            self._camera.fixedcamid = self._cameras[k]
            mujoco.mjv_updateCamera(m, d, self._camera, scene)
            scene.ngeom = 0
            for g in geoms:
                geom = scene.geoms[scene.ngeom]
                mujoco.mjv_initGeom(geom, int(m.geom_type[g]), m.geom_size[g], d.geom_xpos[g],
                                    d.geom_xmat[g], _OPAQUE)
                # mjv_initGeom leaves these to the scene builder (mjv_addGeoms sets them);
                # unset they hold whatever the scene's memory held, and mjr_render reads them:
                # in segment rendering a geom whose segid is negative is not drawn at all.
                geom.transparent = 0
                geom.camdist = 0.0
                geom.objtype = mujoco.mjtObj.mjOBJ_GEOM
                geom.objid = g
                geom.segid = scene.ngeom
                scene.ngeom += 1
            mujoco.mjr_render(mujoco.MjrRect(k * self._w, 0, self._w, self._h), scene,
                              self._context)
        first, last_k = todo[0][0], todo[-1][0]
        span = (last_k - first + 1) * self._w
        buffer = self._buffers.get(span)
        if buffer is None:
            buffer = self._buffers[span] = np.empty((self._h, span), dtype=np.float32)
        mujoco.mjr_readPixels(None, buffer, mujoco.MjrRect(first * self._w, 0, span, self._h),
                              self._context)
        self.stats['depth_renders'] += len(todo)
        # Orthographic depth is linear in the buffer's value (reversed: 1 at the near plane);
        # GL's rows run bottom up. The camera plane lies DIGIT_CAMERA_STANDOFF behind the
        # gel's rest surface.
        z = np.flipud(buffer).astype(np.float64)
        gap_all = (cell_model.DIGIT_CAMERA_STANDOFF - self._far
                   + z * (self._far - self._near)).astype(np.float32)
        for k, geoms, pos, rot in todo:
            c0 = (k - first) * self._w
            gap = np.clip(gap_all[:, c0:c0 + self._w], 0.0, self._thickness)
            if self._off_pad is not None:
                gap[self._off_pad] = 0.0
            gap.setflags(write=False)
            self._last[k] = (geoms, pos, rot, gap)
            gaps[k] = gap
        return gaps

    def render(self):
        """Return {'left': rgb, 'right': rgb}, each uint8 (240, 320, 3)."""
        t0 = time.perf_counter()
        gaps = self.depth_gaps()
        t1 = time.perf_counter()
        out = {name: self.shaders[name].render(gap)
               for name, gap in zip(cell_model.DIGIT_SENSORS, gaps)}
        self.stats['depth_seconds'] += t1 - t0
        self.stats['shading_seconds'] += time.perf_counter() - t1
        self.stats['frames'] += 1
        return out

    def close(self):
        """Free the MuJoCo GL resources, then the GL context they live in.

        Whatever GL context was current stays current: this may run from the garbage
        collector in the middle of another renderer's work.
        """
        if self._context is not None:
            with self._gl.as_current():
                self._context.free()
            self._context = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: B902 - at interpreter exit GL may be gone already
            pass


class Cell:
    """The simulated cell; see the module docstring."""

    def __init__(self, scenario, render=True):
        """Build the model of ``scenario`` (a validated dict) and reset it with seed 0.

        Args:
            scenario: from :func:`ur5_driver_sim.scenario.load_scenario`.
            render: create the wrist camera's offscreen renderer (needs a GL context, e.g.
                ``MUJOCO_GL=egl``), and with DIGIT fingertips their depth renderer; False
                skips them and :meth:`render_camera` and :meth:`render_digits` refuse.

        Raises:
            ValueError: when the control period is not a whole number of physics steps.

        """
        self.scenario = scenario
        phys = scenario['physics']
        self.physics_dt = float(phys['timestep'])
        self.control_dt = float(phys['control_period'])
        ratio = self.control_dt / self.physics_dt
        if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(
                f'physics.control_period ({self.control_dt:g} s) must be a whole number of '
                f'physics.timestep ({self.physics_dt:g} s), got {ratio:g}')
        self.substeps = int(round(ratio))
        self.joint_names = kinematics.JOINT_NAMES
        self._tool = cell_model.tool_transform(scenario)
        self._extrinsic_nominal = cell_model.nominal_camera_extrinsic(scenario)
        self._hand_eye, self._hand_eye_rotation = hand_eye_error(scenario)
        self._extrinsic_true = self._extrinsic_nominal @ self._hand_eye
        self._scene = cell_model.nominal_scene(scenario)
        self.model = cell_model.compile_model(scenario, self._scene, self._extrinsic_true)
        self.data = mujoco.MjData(self.model)
        self._index()
        grip = scenario['gripper']
        self._tip = grip['fingertip_kinds'][grip['fingertips']]
        robot = scenario['robot']
        # Velocity feed-forward through the position servo: with ctrl = q + (kv / kp) qd_ref
        # its force is kp (q_ref - q) + kv (qd_ref - qd), so kv damps without lagging.
        kp = np.asarray(robot['servo_kp'], dtype=float)
        self._ff_gain = np.asarray(robot['servo_kv'], dtype=float) / kp
        self._max_joint_speed = math.radians(robot['max_joint_speed_deg'])
        self._renderer = None
        self._render_option = None
        if render:
            cam = scenario['camera']
            self._renderer = mujoco.Renderer(self.model, cam['height'], cam['width'])
            self._render_option = mujoco.MjvOption()
            # Groups 0-3: collision primitives are the cell's visible shapes; group 4 holds
            # the sites, group 5 the switched-off vials of vacant slots.
            self._render_option.geomgroup[:] = (1, 1, 1, 1, 0, 0)
            self._render_option.sitegroup[:] = (0, 0, 0, 0, 0, 0)
        self._digits = None
        if render and self.has_digits:
            self._digits = _DigitSensors(self)
        self.reset(0)

    # --- set-up -------------------------------------------------------------------------------

    def _index(self):
        m = self.model

        def idx(kind, name):
            i = mujoco.mj_name2id(m, kind, name)
            if i < 0:
                raise RuntimeError(f'cell model lacks {name}')
            return i

        body, geom, joint = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM, \
            mujoco.mjtObj.mjOBJ_JOINT
        arm_joints = [idx(joint, n) for n in kinematics.JOINT_NAMES]
        self._arm_qadr = np.array([m.jnt_qposadr[j] for j in arm_joints])
        self._arm_dofadr = np.array([m.jnt_dofadr[j] for j in arm_joints])
        fingers = [idx(joint, n) for n in cell_model.FINGER_JOINTS]
        self._finger_qadr = np.array([m.jnt_qposadr[j] for j in fingers])
        self._finger_dofadr = np.array([m.jnt_dofadr[j] for j in fingers])
        act = mujoco.mjtObj.mjOBJ_ACTUATOR
        self._arm_act = np.array([idx(act, n) for n in kinematics.JOINT_NAMES])
        self._finger_act = np.array([idx(act, n) for n in cell_model.FINGER_ACTUATORS])
        vial_joint = idx(joint, cell_model.VIAL_JOINT)
        self._vial_qadr = m.jnt_qposadr[vial_joint]
        self._vial_dofadr = m.jnt_dofadr[vial_joint]
        self._vial_body = idx(body, cell_model.VIAL_BODY)
        self._vial_geom = idx(geom, cell_model.VIAL_GEOM)
        self._pad_geoms = np.array([idx(geom, n) for n in cell_model.PAD_GEOMS])
        self._tcp_site = idx(mujoco.mjtObj.mjOBJ_SITE, cell_model.TCP_SITE)
        self._flange_body = idx(body, cell_model.FLANGE_BODY)
        self._home_key = idx(mujoco.mjtObj.mjOBJ_KEY, cell_model.HOME_KEY)
        gripper_bodies = [self._flange_body] + [idx(body, n) for n in cell_model.FINGER_BODIES]
        target = idx(body, cell_model.TARGET_RACK_BODY)
        pickup = idx(body, cell_model.PICKUP_RACK_BODY)
        bench = idx(body, cell_model.BENCH_BODY)
        self._target_body = target
        self._pickup_body = pickup
        self._is_gripper = np.isin(m.geom_bodyid, gripper_bodies)
        self._is_target = m.geom_bodyid == target
        # Bounding spheres (with contact margins) of the target rack's geoms and the vial: a
        # control period whose start has the vial's sphere farther from the sphere around
        # the whole rack (``_sphere_around_target``) than it can travel in the period cannot
        # make a vial-rack contact, and its substeps skip the contact scan of the peak force
        # (27 us a substep in Python; it ran on every substep with any contact, the grasp's
        # included). A rack that can move, or a geom without a bounding sphere (a plane),
        # keeps the scan on every substep.
        self._contact_buffer = np.zeros(6)     # mj_contactForce's output
        self._target_geoms = np.nonzero(self._is_target)[0]
        self._target_reach = m.geom_rbound[self._target_geoms] + \
            m.geom_margin[self._target_geoms]
        self._vial_reach = float(m.geom_rbound[self._vial_geom] + m.geom_margin[self._vial_geom])
        self._scan_always = bool(m.body_jntnum[target] > 0 or m.body_mocapid[target] >= 0 or
                                 np.any(m.geom_rbound[self._target_geoms] <= 0.0))
        self._target_sphere = None      # set at each reset (_sphere_around_target)
        self._is_pickup = m.geom_bodyid == pickup
        self._is_bench = m.geom_bodyid == bench

    # --- reset --------------------------------------------------------------------------------

    def reset(self, seed):
        """Start a new trial: new target-rack scene from ``seed``, vial at pick-up, arm home.

        Returns:
            The :meth:`truth` right after the reset.

        """
        seed = int(seed)
        self._seed = seed
        self._scene = sample_scene(self.scenario, seed)
        m, d = self.model, self.data
        cell_model.apply_scene(m, self.scenario, self._scene)
        mujoco.mj_resetDataKeyframe(m, d, self._home_key)
        d.qpos[self._vial_qadr:self._vial_qadr + 3] = cell_model.vial_start_position(
            self.scenario, self._scene)
        d.qpos[self._vial_qadr + 3:self._vial_qadr + 7] = (1.0, 0.0, 0.0, 0.0)
        home = np.asarray(self.scenario['robot']['home_joint_positions'], dtype=float)
        self._q_target = home.copy()
        self._q_previous = home.copy()
        open_half = cell_model.stroke_half_of(self.scenario)
        self._grip_target = 2.0 * open_half
        self._grip_setpoint = open_half
        self._grip_speed = float(self.scenario['gripper']['speed_default'])
        self._set_grip_force(float(self.scenario['gripper']['force_default']))
        self._grip_blocked = False
        d.ctrl[self._arm_act] = home
        d.ctrl[self._finger_act] = open_half
        mujoco.mj_forward(m, d)
        self._peak_force = 0.0
        self._target_sphere = self._sphere_around_target()
        self._grasped = False
        self._grasp_offset = 0.0
        self._update_grasp()
        if self._digits is not None:
            self._digits.reseed(seed)
        return self.truth()

    # --- arm ----------------------------------------------------------------------------------

    @property
    def time(self):
        """Simulated time since the last reset [s]."""
        return float(self.data.time)

    def joint_positions(self):
        """Return the 6 arm joint angles [rad] in :data:`kinematics.JOINT_NAMES` order."""
        return self.data.qpos[self._arm_qadr].copy()

    def joint_velocities(self):
        """Return the 6 arm joint velocities [rad/s]."""
        return self.data.qvel[self._arm_dofadr].copy()

    def set_joint_targets(self, q):
        """Set the servo targets of the 6 arm joints [rad] for the next control period.

        Raises:
            ValueError: when q is not 6 finite numbers.

        """
        try:
            q = np.asarray(q, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f'joint targets must be 6 numbers [rad]: {exc}') from None
        if q.shape != (6,):
            raise ValueError(f'joint targets must have shape (6,), got {q.shape}')
        if not np.all(np.isfinite(q)):
            raise ValueError(f'joint targets must be finite, got {q.tolist()}')
        self._q_target = q.copy()

    def joint_targets(self):
        """Return the current servo targets [rad]."""
        return self._q_target.copy()

    # --- gripper ------------------------------------------------------------------------------

    def _set_grip_force(self, force):
        # The fitted fingertip may take less than the 2F-85 can give (the DIGIT's gel).
        self._grip_force = min(force, float(self._tip['max_force']))
        self.model.actuator_forcerange[self._finger_act] = (-self._grip_force, self._grip_force)

    def command_gripper(self, width, speed, force):
        """Start moving the fingers toward ``width`` [m] at ``speed`` [m/s] with ``force`` [N].

        Non-blocking: the finger setpoint ramps at ``speed`` (of the opening width) toward
        ``width``; the fingers' force limit is ``force`` (clamped to the fitted fingertip's
        ``max_force``). Watch :meth:`gripper_state`.

        Raises:
            ValueError: on a non-finite value, or one outside the 2F-85's stroke, speed or
                force range.

        """
        g = self.scenario['gripper']
        for name, value, (lo, hi), unit in (('width', width, g['stroke'], 'm'),
                                            ('speed', speed, g['speed_range'], 'm/s'),
                                            ('force', force, g['force_range'], 'N')):
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ValueError(f'gripper {name} must be a number, got {value!r}') from None
            if not math.isfinite(value) or not lo <= value <= hi:
                raise ValueError(f'gripper {name} {value!r} {unit} outside the Robotiq 2F-85 '
                                 f'range [{lo:g}, {hi:g}] {unit}')
        self._grip_target = float(width)
        self._grip_speed = float(speed)
        self._set_grip_force(float(force))
        self._grip_blocked = False
        # The ramp starts where the fingers are, not where a stalled setpoint was left.
        self._grip_setpoint = float(np.mean(self.data.qpos[self._finger_qadr]))

    def gripper_width(self):
        """Return the distance between the two pads [m]."""
        return float(np.sum(self.data.qpos[self._finger_qadr]))

    def gripper_state(self):
        """Return dict(width, target, moving, object_detected, force) of the gripper.

        ``object_detected``: the fingers stopped short of the target while squeezing (or,
        opening, were held back), as the 2F-85 reports it; ``force`` is the force limit in
        use [N].
        """
        width = self.gripper_width()
        speed = float(np.max(np.abs(self.data.qvel[self._finger_dofadr])))
        ramping = abs(2.0 * self._grip_setpoint - self._grip_target) > 1e-9
        moving = (ramping and not self._grip_blocked) or speed > _FINGER_STILL
        gap = abs(width - self._grip_target)
        detected = (not moving) and gap > self.scenario['gripper']['object_detection_gap']
        return dict(width=width, target=self._grip_target, moving=bool(moving),
                    object_detected=bool(detected), force=self._grip_force)

    def _ramp_gripper(self, dt):
        target_half = self._grip_target / 2.0
        step = self._grip_speed / 2.0 * dt
        delta = target_half - self._grip_setpoint
        self._grip_setpoint += max(-step, min(step, delta))
        # The 2F-85 stops and reports an object once its fingers stall short of the request:
        # the setpoint jumps to the request so the finger pushes with the full force limit.
        if not self._grip_blocked and abs(delta) > 0.0:
            q = self.data.qpos[self._finger_qadr]
            lag = abs(self._grip_setpoint - float(np.mean(q)))
            speed = float(np.max(np.abs(self.data.qvel[self._finger_dofadr])))
            if lag > self.scenario['gripper']['object_detection_gap'] / 2.0 and \
                    speed < _FINGER_STILL:
                self._grip_blocked = True
        if self._grip_blocked:
            self._grip_setpoint = target_half

    # --- stepping -----------------------------------------------------------------------------

    def control_step(self):
        """Advance one control period: ``substeps`` physics steps, servo and gripper updated."""
        m, d = self.model, self.data
        q0, q1 = self._q_previous, self._q_target
        qd = np.clip((q1 - q0) / self.control_dt, -self._max_joint_speed, self._max_joint_speed)
        feed = self._ff_gain * qd
        n = self.substeps
        scan = self._vial_may_touch_target()
        for k in range(n):
            # Targets come every control period; the servo interpolates between them.
            d.ctrl[self._arm_act] = q0 + (q1 - q0) * ((k + 1) / n) + feed
            self._ramp_gripper(self.physics_dt)
            d.ctrl[self._finger_act] = self._grip_setpoint
            mujoco.mj_step(m, d)
            if scan and d.ncon:
                force = self._vial_rack_force()
                if force > self._peak_force:
                    self._peak_force = force
        self._q_previous = q1.copy()
        self._update_grasp()

    # --- contacts -----------------------------------------------------------------------------

    def _contacts(self):
        """Return the (ncon, 2) geom ids of the active contacts (row i is contact i)."""
        n = self.data.ncon
        if n == 0:
            return np.zeros((0, 2), dtype=int)
        return self.data.contact.geom[:n]

    def _contact_world_forces(self, index):
        """Return the forces (k, 3) on geom2 of the contacts ``index`` from geom1, in base_link
        [N], row by row in the order given."""
        d = self.data
        local = self._contact_buffer
        out = np.empty((len(index), 3))
        for row, i in enumerate(index):
            mujoco.mj_contactForce(self.model, d, int(i), local)
            out[row] = local[:3]
        # mj_contactForce is in the contact frame (rows: normal, tangents); the normal points
        # from geom1 to geom2, so this is the force geom1 exerts on geom2. One batched
        # product for all contacts (the per-contact numpy calls cost 7 us each, 142 us a
        # substep for a vial on a rim), the same arithmetic as frame.T @ f row by row.
        frames = d.contact.frame[index].reshape(-1, 3, 3)
        return np.matmul(frames.transpose(0, 2, 1), out[:, :, None])[:, :, 0]

    def _sphere_around_target(self):
        """(centre, radius) of a sphere holding every target rack geom's bounding sphere and
        contact margin, where the scene puts the rack (it does not move within a scene)."""
        if self._scan_always:
            return None
        xpos = self.data.geom_xpos[self._target_geoms]
        centre = xpos.mean(axis=0)
        radius = float(np.max(np.linalg.norm(xpos - centre, axis=1) + self._target_reach))
        return centre, radius

    def _vial_may_touch_target(self):
        """False only when no vial-rack contact can arise within the next control period.

        The vial's bounding sphere must come within reach of the rack's (one sphere holding
        every rack geom's, set at the reset: a per-geom test over the 943 geoms of the
        reference rack cost 84 us a tick): the gap now less the distance the vial can close
        in one period (twice its speed, plus 20 mm) decides.
        """
        if self._target_sphere is None:
            return True
        d = self.data
        centre, radius = self._target_sphere
        speed = float(np.linalg.norm(d.qvel[self._vial_dofadr:self._vial_dofadr + 3]))
        travel = 0.02 + 2.0 * speed * self.control_dt
        gap = float(np.linalg.norm(d.geom_xpos[self._vial_geom] - centre)) - radius
        return gap < self._vial_reach + travel

    def _vial_rack_force(self):
        """Return |total force| on the vial from the target rack and its vials [N]."""
        pairs = self._contacts()
        vial = self._vial_geom
        on_vial = (pairs[:, 1] == vial) & self._is_target[pairs[:, 0]]
        index = np.nonzero(on_vial | ((pairs[:, 0] == vial) & self._is_target[pairs[:, 1]]))[0]
        if len(index) == 0:
            return 0.0
        forces = self._contact_world_forces(index)
        forces[~on_vial[index]] *= -1.0     # the vial is geom1: the force on it is -f
        # Rows summed in order from the first (numpy reduces axis 0 row after row), as the
        # scalar loop did.
        return float(np.linalg.norm(forces.sum(axis=0)))

    def _touching(self, geom_a, mask):
        pairs = self._contacts()
        return bool(np.any(((pairs[:, 0] == geom_a) & mask[pairs[:, 1]])
                           | ((pairs[:, 1] == geom_a) & mask[pairs[:, 0]])))

    def _pads_on_vial(self):
        pairs = self._contacts()
        vial = self._vial_geom
        on = []
        for pad in self._pad_geoms:
            on.append(bool(np.any(((pairs[:, 0] == vial) & (pairs[:, 1] == pad))
                                  | ((pairs[:, 1] == vial) & (pairs[:, 0] == pad)))))
        return all(on)

    def _update_grasp(self):
        self._grasped = self._pads_on_vial()
        if self._grasped:
            self._grasp_offset = self._grasp_geometry()[0]

    def _grasp_geometry(self):
        """Return (offset along the pad's horizontal axis, V_h) of the vial in the TCP frame."""
        tcp = self.tcp_pose()
        vial = self.vial_pose()
        axis = vial[:3, 2]
        bottom = vial[:3, 3]
        # The point of the vial axis nearest the TCP.
        s = float(np.dot(tcp[:3, 3] - bottom, axis))
        nearest = bottom + s * axis
        local = tcp[:3, :3].T @ (nearest - tcp[:3, 3])
        down = float(tcp[:3, 2] @ (bottom - tcp[:3, 3]))
        # Grip axis is tool x; the pad's horizontal axis is tool y.
        return float(local[1]), down

    def external_wrench(self):
        """Return (force (3,), torque (3,)) on the gripper from the environment, at the TCP.

        In base_link [N, N m]: the sum of contact forces between {tool0 body, fingers, pads,
        and the vial when it is grasped} and everything else, torques about the TCP. Contacts
        between the fingers and the grasped vial are internal and do not count; the payload's
        weight does not appear (an ideal, payload-compensated F/T sensor).
        """
        group = self._is_gripper.copy()
        if self._grasped:
            group[self._vial_geom] = True
        pairs = self._contacts()
        force, torque = np.zeros(3), np.zeros(3)
        if len(pairs) == 0:
            return force, torque
        in1, in2 = group[pairs[:, 0]], group[pairs[:, 1]]
        index = np.nonzero(in1 != in2)[0]
        if len(index) == 0:
            return force, torque
        tcp = self.data.site_xpos[self._tcp_site]
        forces = self._contact_world_forces(index)
        forces[in1[index]] *= -1.0          # the gripper is geom1: the force on it is -f
        torques = np.cross(self.data.contact.pos[index] - tcp, forces)
        return force + forces.sum(axis=0), torque + torques.sum(axis=0)

    # --- poses --------------------------------------------------------------------------------

    def tcp_pose(self):
        """Return the TCP (pad centre) pose in base_link, 4x4."""
        return _pose(self.data.site_xpos[self._tcp_site], self.data.site_xmat[self._tcp_site])

    def flange_pose(self):
        """Return the tool0 (flange) pose in base_link, 4x4."""
        b = self._flange_body
        return _pose(self.data.xpos[b], self.data.xmat[b])

    def tool_transform(self):
        """Return tool0 -> TCP, 4x4 (constant: the fingers move symmetrically)."""
        return self._tool.copy()

    def vial_pose(self):
        """Return the vial frame (centre of its bottom face, z along its axis) in base_link."""
        b = self._vial_body
        return _pose(self.data.xpos[b], self.data.xmat[b])

    def vial_in_grasp_height(self):
        """Return V_h, the distance from the TCP down to the vial's bottom [m], or None.

        None while the vial is not held between both pads.
        """
        if not self._grasped:
            return None
        return self._grasp_geometry()[1]

    # --- camera -------------------------------------------------------------------------------

    def camera_intrinsics(self):
        """Return dict(width, height, fx, fy, cx, cy) of the wrist camera (pixels)."""
        c = self.scenario['camera']
        return dict(width=int(c['width']), height=int(c['height']), fx=float(c['fx']),
                    fy=float(c['fy']), cx=float(c['cx']), cy=float(c['cy']))

    def nominal_camera_extrinsic(self):
        """Return tool0 -> camera_color_optical_frame as calibrated (no hand-eye error)."""
        return self._extrinsic_nominal.copy()

    def camera_pose(self, true=True):
        """Return camera_color_optical_frame in base_link: true, or as the calibration says."""
        X = self._extrinsic_true if true else self._extrinsic_nominal
        return self.flange_pose() @ X

    def render_camera(self):
        """Return the wrist camera's RGB image (H, W, 3) uint8, from the true camera pose.

        Raises:
            RuntimeError: when the cell was made with ``render=False``.

        """
        if self._renderer is None:
            raise RuntimeError('this Cell was created with render=False: no camera renderer')
        self._renderer.update_scene(self.data, camera=cell_model.CAMERA,
                                    scene_option=self._render_option)
        return self._renderer.render()

    # --- DIGIT fingertips ---------------------------------------------------------------------

    @property
    def has_digits(self):
        """True when the scenario fits DIGIT fingertips (``gripper.fingertips: digit``)."""
        return self.scenario['gripper']['fingertips'] == 'digit'

    def _digit_sensors(self):
        if not self.has_digits:
            raise RuntimeError(
                f"this Cell's fingertips are '{self.scenario['gripper']['fingertips']}': no "
                'DIGIT sensors (set the scenario key gripper.fingertips: digit)')
        if self._digits is None:
            raise RuntimeError('this Cell was created with render=False: no DIGIT renderer')
        return self._digits

    def digit_indentation(self):
        """Return {'left': depth_gap, 'right': depth_gap} of the DIGIT gels now.

        Each is float32 (240, 320) [m]: how far the touching object lies inside the gel's
        rest surface at each pixel, 0 where nothing presses. Image axes as
        :meth:`render_digits`.

        Raises:
            RuntimeError: without DIGIT fingertips, or when made with ``render=False``.

        """
        digits = self._digit_sensors()
        out = {}
        for name, gap in zip(cell_model.DIGIT_SENSORS, digits.depth_gaps()):
            out[name] = (np.zeros(tuple(reversed(cell_model.DIGIT_IMAGE_SIZE)), np.float32)
                         if gap is None else upsample_bilinear(gap, digits.downsample))
        return out

    def digit_render_stats(self):
        """Return what :meth:`render_digits` cost since the cell was made (for benchmarks).

        dict(frames: calls (each renders both sensors), depth_renders: depth images rendered
        (a pad that touches nothing, or whose contact has not moved, needs none),
        depth_seconds: wall time finding contacts and rendering depth, shading_seconds: wall
        time shading, with noise, both sensors' frames).

        Raises:
            RuntimeError: as :meth:`render_digits`.

        """
        return dict(self._digit_sensors().stats)

    def render_digits(self):
        """Return {'left': rgb, 'right': rgb}: the DIGIT frames now, uint8 (240, 320, 3).

        Each image shows the middle 20 x 15 mm of its pad's gel (``cell_model.DIGIT_WINDOW``)
        as the sensor's camera sees it from inside the pad: image rows run down the pad
        (tool0 +z, away from the flange), image columns across it along tool0 -y for the left
        pad (at tool0 +x) and +y for the right one, so a vial off centre along tool0 y shows
        on opposite sides of the two images. A pressed vial is a bright band along its axis;
        each sensor has its own background and fresh noise per frame (seeded by the reset).

        Raises:
            RuntimeError: without DIGIT fingertips (``gripper.fingertips`` is not
                ``digit``), or when the cell was made with ``render=False``.

        """
        return self._digit_sensors().render()

    def close(self):
        """Free the renderers (their GL contexts); the cell can still step."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._digits is not None:
            self._digits.close()
            self._digits = None

    # --- truth --------------------------------------------------------------------------------

    def slot_centres(self):
        """Return the (N, 3) target slot centres on the true top face, in base_link."""
        t = self.scenario['target_rack']
        offsets = cell_model.slot_offsets(t['rows'], t['columns'], t['pitch'])
        T = cell_model.rack_pose(self._scene)
        local = np.column_stack([offsets, np.zeros(len(offsets)), np.ones(len(offsets))])
        return (local @ T.T)[:, :3]

    def _classify(self):
        """Return (state, slot index) of the vial (see the module's VIAL_STATES)."""
        s = self.scenario
        vial = self.vial_pose()
        bottom = vial[:3, 3]
        tilt = math.acos(max(-1.0, min(1.0, float(vial[2, 2]))))
        r_vial = s['vial']['diameter'] / 2.0
        t = s['target_rack']
        T = cell_model.rack_pose(self._scene)
        local = invert_transform(T) @ np.append(bottom, 1.0)
        offsets = cell_model.slot_offsets(t['rows'], t['columns'], t['pitch'])
        lateral = np.linalg.norm(offsets - local[:2], axis=1)
        nearest = int(np.argmin(lateral))
        # The hole is a 12-gon: a vial may sit up to its corner radius off centre.
        r_hole = t['slot_diameter'] / 2.0 / math.cos(math.pi / 12.0)
        floor = -(t['height'] - t['plate_thickness'])
        over_hole = lateral[nearest] < r_hole
        if over_hole and lateral[nearest] <= r_hole - r_vial + 0.0005 and \
                tilt <= _SEATED_TILT and (local[2] <= floor + _SEATED_HEIGHT or (
                    self._grasped and local[2] <= -_INSERTED_DEPTH)):
            return 'in_slot', nearest
        if over_hole and local[2] < -_PARTIAL_DEPTH:
            return 'partial', nearest
        p = s['pickup_rack']
        P = cell_model.pickup_pose(s)
        plocal = invert_transform(P) @ np.append(bottom, 1.0)
        pslot = cell_model.pickup_slot_offsets(s)[0]
        if np.linalg.norm(pslot - plocal[:2]) < p['slot_diameter'] / 2.0 and \
                plocal[2] < -_PARTIAL_DEPTH:
            return 'at_pickup', -1
        cell = np.max(np.abs(offsets[nearest] - local[:2])) <= t['pitch'] / 2.0
        over = nearest if cell else -1
        if self._grasped:
            return 'in_grasp', over
        vial_geom = self._vial_geom
        on_rack = self._touching(vial_geom, self._is_target | self._is_pickup)
        if on_rack and not self._touching(vial_geom, self._is_bench):
            return 'on_rack', over
        return 'fallen', -1

    def truth(self):
        """Return the ground truth of the scene now (see vial_msgs/SceneTruth).

        Keys: seed, rack_pose (4x4, top-face centre), rows, columns, pitch, slot_diameter,
        rack_height (true), slot_centres ((N, 3), on the true top face), slot_occupied ((N,)),
        vial_state (one of VIAL_STATES), vial_slot (-1: none), vial_pose (4x4, bottom-face
        centre), vial_grasp_offset (m along the pad's horizontal axis; the last value while
        grasped), vial_tilt (rad), contact_force and peak_contact_force (N, vial against the
        target rack and its vials), camera_pose (true, 4x4), hand_eye_error ((3,) true minus
        nominal camera position in base_link, m), rack_height_error (m); and, beyond the
        message: hand_eye_rotation_error ((3,) rad, rotation vector in the optical frame),
        camera_mount (4x4, true tool0 -> optical frame, what a hand-eye calibration should
        find), board_pose (4x4, the ChArUco pattern's frame, :func:`cell_model.board_pose`;
        None without ``calibration_board.enabled``), rack_height_nominal, gripper_width,
        vial_grasped, time.
        """
        t = self.scenario['target_rack']
        vial = self.vial_pose()
        state, slot = self._classify()
        camera = self.camera_pose(true=True)
        return dict(
            seed=self._seed,
            rack_pose=cell_model.rack_pose(self._scene),
            rows=int(t['rows']), columns=int(t['columns']), pitch=float(t['pitch']),
            slot_diameter=float(t['slot_diameter']),
            rack_height=float(self._scene.rack_height),
            slot_centres=self.slot_centres(),
            slot_occupied=np.array(self._scene.occupied, dtype=bool),
            vial_state=state, vial_slot=int(slot), vial_pose=vial,
            vial_grasp_offset=float(self._grasp_offset),
            vial_tilt=math.acos(max(-1.0, min(1.0, float(vial[2, 2])))),
            contact_force=self._vial_rack_force(),
            peak_contact_force=float(self._peak_force),
            camera_pose=camera,
            hand_eye_error=camera[:3, 3] - self.camera_pose(true=False)[:3, 3],
            rack_height_error=float(self._scene.rack_height - t['height']),
            hand_eye_rotation_error=self._hand_eye_rotation.copy(),
            camera_mount=self._extrinsic_true.copy(),
            board_pose=(cell_model.board_pose(self.scenario, self._scene)
                        if self.scenario['calibration_board']['enabled'] else None),
            rack_height_nominal=float(t['height']),
            gripper_width=self.gripper_width(),
            vial_grasped=bool(self._grasped),
            time=self.time)
