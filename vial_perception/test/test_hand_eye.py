"""Hand-eye calibration: board detection, the solver on known poses, refusals, the file.

The camera here is synthetic: the printed board warped into a 640 x 480 image by the
homography of its true pose (no MuJoCo), so each test knows the exact answer. The run in the
simulated cell is ``test_calibrate_hand_eye_node.py``.
"""

import math

import cv2
import numpy as np
import pytest
import yaml

from vial_perception import calibrate_hand_eye as tool
from vial_perception import geometry
from vial_perception import hand_eye as he

SPEC = he.BoardSpec((8, 6), 0.028, 0.021, 'DICT_5X5_100')
INTRINSICS = he.Intrinsics.from_values(640, 480, [615, 0, 320, 0, 615, 240, 0, 0, 1])
# A mount near the reference's (tool0 -> optical [0, -0.09, 0.04]) with a hand-eye error of
# about a millimetre and a tenth of a degree, and a board on the bench, turned and upside
# down (its z axis points into the bench).
X_TRUE = geometry.transform([0.0011, -0.0905, 0.0392], [0.0012, -0.0016, 0.0009])
B_TRUE = geometry.transform([-0.60, -0.05, 0.003], [math.pi, 0.0, 0.4])
TCP_OFFSET = geometry.transform([0.0, 0.0, 0.15])
X_NOMINAL = geometry.transform([0.0, -0.09, 0.04])


def _start_camera():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])     # looking straight down
    T[:3, 3] = (-0.50, -0.10, 0.55)
    return T


# --- a synthetic camera -----------------------------------------------------------------------

PPM = 4000          # board image pixels per metre
MARGIN_PX = 40      # white paper around the pattern
_PRINT = SPEC.board().generateImage((int(8 * 0.028 * PPM) + 2 * MARGIN_PX,
                                     int(6 * 0.028 * PPM) + 2 * MARGIN_PX),
                                    marginSize=MARGIN_PX, borderBits=1)


def render(T_cam_board, cover=None):
    """The board seen by INTRINSICS at ``T_cam_board``; ``cover``: a (x0, y0, x1, y1) patch."""
    # Board-image pixel centre s is at x = (s + 0.5 - margin) / PPM on the board.
    S = np.array([[1.0 / PPM, 0, (0.5 - MARGIN_PX) / PPM],
                  [0, 1.0 / PPM, (0.5 - MARGIN_PX) / PPM], [0, 0, 1.0]])
    H = INTRINSICS.K @ np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1],
                                        T_cam_board[:3, 3]]) @ S
    image = cv2.warpPerspective(_PRINT, H, (640, 480), flags=cv2.INTER_AREA,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=110)
    if cover is not None:
        x0, y0, x1, y1 = cover
        image[y0:y1, x0:x1] = 110
    return image


def views_of(cameras, noise_px, seed=0):
    """(tool poses, BoardViews) of camera poses, from projected corners with pixel noise."""
    rng = np.random.default_rng(seed)
    objects = SPEC.board().getChessboardCorners().astype(np.float64)
    tools, views = [], []
    for T_cam in cameras:
        C = geometry.invert(T_cam) @ B_TRUE
        noise = rng.normal(0.0, noise_px, (len(objects), 2))
        pixels = he._project(objects, C, INTRINSICS) + noise
        ok, r, t = cv2.solvePnP(objects, pixels, INTRINSICS.K, None, flags=cv2.SOLVEPNP_IPPE)
        r, t = cv2.solvePnPRefineLM(objects, pixels, INTRINSICS.K, None, r, t)
        views.append(he.BoardView(np.arange(len(objects)), pixels, objects,
                                  he._transform(r, t), 0.0))
        tools.append(T_cam @ geometry.invert(X_TRUE))
    return tools, views


def planned_cameras(views=he.DEFAULT_VIEWS):
    return he.plan_views(B_TRUE, SPEC, _start_camera(), he.DEFAULT_DISTANCE, views)


# --- detection ----------------------------------------------------------------------------------

def test_the_board_is_found_and_its_pose_is_that_of_the_image():
    T = geometry.invert(_start_camera()) @ B_TRUE
    view = he.detect_board(SPEC, render(T), INTRINSICS)
    assert len(view.ids) == SPEC.corner_count == 35
    assert view.rms < 0.3
    assert np.linalg.norm(view.T_cam_board[:3, 3] - T[:3, 3]) < 0.5e-3
    assert math.degrees(he.rotation_angle(view.T_cam_board[:3, :3].T @ T[:3, :3])) < 0.2


def test_a_frame_without_the_board_a_partial_board_or_another_size_is_refused():
    T = geometry.invert(_start_camera()) @ B_TRUE
    with pytest.raises(he.BoardNotSeen, match='board not in view: no ArUco marker'):
        he.detect_board(SPEC, np.full((480, 640), 110, np.uint8), INTRINSICS)
    with pytest.raises(he.BoardNotSeen, match=r'board partly seen: \d of 35 corners'):
        he.detect_board(SPEC, render(T, cover=(0, 0, 640, 260)), INTRINSICS)
    with pytest.raises(he.BoardNotSeen, match='the image is 320 x 240, the camera info 640'):
        he.detect_board(SPEC, np.zeros((240, 320), np.uint8), INTRINSICS)
    other = he.BoardSpec((8, 6), 0.028, 0.021, 'DICT_4X4_50')    # another board's markers
    with pytest.raises(he.BoardNotSeen, match='board not in view'):
        he.detect_board(other, render(T), INTRINSICS)


@pytest.mark.parametrize('k', [[0.0] * 9, [615, 0, 320, 0, float('nan'), 240, 0, 0, 1], [1, 2]])
def test_missing_intrinsics_are_refused(k):
    with pytest.raises(ValueError, match='camera intrinsics missing or invalid'):
        he.Intrinsics.from_values(640, 480, k)


# --- the solver on known poses ----------------------------------------------------------------

def test_exact_views_give_the_exact_mount_with_every_closed_form():
    tools, views = views_of(planned_cameras(), noise_px=0.0)
    solution = he.solve(tools, views, INTRINSICS)
    dt, dr = he.mount_error(solution.X, X_TRUE)
    assert dt < 1e-7 and dr < 1e-7
    assert np.allclose(solution.B, B_TRUE, atol=1e-7)
    for name, method in solution.methods.items():
        if name == 'andreff':    # OpenCV 5.1 refuses these views (hand_eye.compare_methods)
            continue
        assert method.X is not None, f'{name}: {method.error}'
        assert he.mount_error(method.X, X_TRUE)[0] < 1e-6


def test_the_refinement_recovers_the_mount_within_its_accuracy_at_the_detectors_noise():
    """0.1 px of corner noise (measured on the rendered frames: 0.04-0.1 px RMS), 11 views.

    The stated accuracy: within 0.25 mm and 0.04 deg (measured here 0.14 mm, 0.020 deg);
    the closed forms alone are 0.5-0.6 mm off on the same views, the refinement is better
    than the best of them.
    """
    tools, views = views_of(planned_cameras(), noise_px=0.1, seed=1)
    solution = he.solve(tools, views, INTRINSICS)
    dt, dr = he.mount_error(solution.X, X_TRUE)
    assert dt < 0.25e-3 and math.degrees(dr) < 0.04
    closed = [he.mount_error(m.X, X_TRUE)[0] for m in solution.methods.values()
              if m.X is not None]
    assert len(closed) >= 4 and dt < min(closed)
    r = solution.residuals
    assert r.views == 11 and r.corners == 385
    assert 0.1 < r.reprojection_px < 0.2          # sqrt(2) x 0.1 px
    assert he.refusals(solution) == []


def test_too_few_views_or_views_turning_about_one_axis_are_refused():
    tools, views = views_of(planned_cameras()[:4], noise_px=0.05)
    assert any('too few views: 4' in r for r in he.refusals(he.solve(tools, views, INTRINSICS)))
    with pytest.raises(he.CalibrationError, match='too few views: 2'):
        he.solve(tools[:2], views[:2], INTRINSICS)
    # Rolls about the optical axis only: every motion turns about the same axis.
    rolls = [(0, 0, r) for r in (-40, -25, -10, 0, 10, 25, 40)]
    tools, views = views_of(planned_cameras(rolls), noise_px=0.05)
    assert he.view_diversity(tools)[1] < 0.01
    try:
        reasons = he.refusals(he.solve(tools, views, INTRINSICS))
    except he.CalibrationError as e:      # or no closed form at all: refused either way
        reasons = [str(e)]
    assert any('too alike' in r for r in reasons), reasons


def test_a_board_that_moved_during_the_calibration_is_refused():
    global B_TRUE
    cameras = planned_cameras()
    tools, views = views_of(cameras[:6], noise_px=0.05)
    saved = B_TRUE
    try:
        B_TRUE = geometry.transform([0.002, 0.0, 0.0]) @ saved     # knocked 2 mm aside
        more_tools, more_views = views_of(cameras[6:], noise_px=0.05)
    finally:
        B_TRUE = saved
    solution = he.solve(tools + more_tools, views + more_views, INTRINSICS)
    reasons = he.refusals(solution)
    assert any('reprojection error' in r or 'scatter' in r for r in reasons), reasons


def test_the_plan_looks_at_the_board_centre_from_its_distance():
    centre = (B_TRUE @ np.append(SPEC.centre, 1.0))[:3]
    for (tilt, _, _), T in zip(he.DEFAULT_VIEWS, planned_cameras()):
        to_centre = centre - T[:3, 3]
        assert np.linalg.norm(to_centre) == pytest.approx(he.DEFAULT_DISTANCE)
        assert T[:3, 2] @ to_centre / np.linalg.norm(to_centre) == pytest.approx(1.0)
        # Tilted from the board's normal (its z axis points into the bench).
        cos_tilt = min(1.0, float(T[:3, 2] @ B_TRUE[:3, 2]))
        assert math.degrees(math.acos(cos_tilt)) == pytest.approx(tilt, abs=1e-5)
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3))
    assert np.allclose(planned_cameras()[0][:3, :3], _start_camera()[:3, :3])


# --- the routine against a fake arm and camera -------------------------------------------------

class FakeCell:
    """An arm that reaches poses at once (or refuses some) and the synthetic camera."""

    def __init__(self, unreachable=(), board_visible=True):
        self.T_tcp = _start_camera() @ geometry.invert(X_TRUE) @ TCP_OFFSET
        self.moves = []
        self.unreachable = set(unreachable)
        self.board_visible = board_visible

    def tcp(self):
        return self.T_tcp.copy()

    def move(self, T):
        self.moves.append(T.copy())
        if len(self.moves) in self.unreachable:
            raise tool.MoveFailed('unreachable: inverse kinematics found no solution')
        self.T_tcp = T.copy()

    def frame_after_rest(self, settle):
        T_cam = self.T_tcp @ geometry.invert(TCP_OFFSET) @ X_TRUE
        C = geometry.invert(T_cam) @ B_TRUE
        image = render(C) if self.board_visible else np.full((480, 640), 110, np.uint8)
        return image, INTRINSICS, self.T_tcp.copy()


def test_the_routine_calibrates_on_the_synthetic_camera_and_goes_back_to_the_start():
    cell = FakeCell()
    start = cell.tcp()
    lines = []
    solution, observations, _ = tool.Routine(cell, cell, SPEC, TCP_OFFSET, X_NOMINAL,
                                             log=lines.append).run()
    assert len(observations) == 11 and len(cell.moves) == 12
    assert np.allclose(cell.tcp(), start)
    dt, dr = he.mount_error(solution.X, X_TRUE)
    assert dt < 0.3e-3 and math.degrees(dr) < 0.05
    assert he.refusals(solution) == []
    assert any('refined from' in line for line in tool.format_solution(solution))


def test_without_the_board_in_view_nothing_moves_and_unreachable_views_are_skipped():
    cell = FakeCell(board_visible=False)
    with pytest.raises(he.BoardNotSeen, match='from the start pose: board not in view.*'
                                              'nothing was moved'):
        tool.Routine(cell, cell, SPEC, TCP_OFFSET, X_NOMINAL, log=lambda line: None).run()
    assert cell.moves == []
    cell = FakeCell(unreachable={2, 3, 4, 5, 6, 7, 8})
    start = cell.tcp()
    lines = []
    solution, observations, _ = tool.Routine(cell, cell, SPEC, TCP_OFFSET, X_NOMINAL,
                                             log=lines.append).run()
    assert len(observations) == 4 and np.allclose(cell.tcp(), start)
    assert sum('skipped: unreachable' in line for line in lines) == 7
    assert any('too few views: 4' in r for r in he.refusals(solution))


# --- the file ------------------------------------------------------------------------------------

def test_a_written_calibration_reads_back_and_a_bad_one_never_replaces_it(tmp_path):
    path = tmp_path / 'hand_eye.yaml'
    he.write_calibration(path, X_TRUE, INTRINSICS)
    X, data = he.load_calibration(path, INTRINSICS)
    assert np.allclose(X, X_TRUE, atol=1e-12)
    assert data['camera']['fx'] == 615.0
    before = path.read_bytes()
    bad = X_TRUE.copy()
    bad[0, 3] = float('nan')
    with pytest.raises(he.CalibrationError, match='not a finite rigid transform'):
        he.write_calibration(path, bad, INTRINSICS)
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]


@pytest.mark.parametrize('edit, match', [
    (lambda d: 'mount_xyz: [0, 0\n', 'is not valid YAML'),
    (lambda d: yaml.safe_dump(dict(d, format='vial_tactile/tactile_calibration')),
     'is not a hand-eye calibration'),
    (lambda d: yaml.safe_dump(dict(d, version=2)), 'version 2, this code reads 1'),
    (lambda d: yaml.safe_dump(dict(d, child_frame='camera_link')), 'not tool0 -> camera_color'),
    (lambda d: yaml.safe_dump({k: v for k, v in d.items() if k != 'mount_rpy'}),
     'mount_rpy must be 3 numbers'),
    (lambda d: yaml.safe_dump(dict(d, mount_xyz=[0.0, float('inf'), 0.0])),
     'mount_xyz must be 3 finite numbers'),
    (lambda d: yaml.safe_dump({k: v for k, v in d.items() if k != 'camera'}),
     'no camera section'),
    (lambda d: yaml.safe_dump(dict(d, camera=dict(d['camera'], width=1280))),
     'made with a 1280 x 480 camera, this one is 640 x 480'),
    (lambda d: yaml.safe_dump(dict(d, camera=dict(d['camera'], fx=600.0))),
     'made with another camera: fx 600 px there, 615 px'),
])
def test_a_malformed_file_or_one_from_another_camera_is_refused(tmp_path, edit, match):
    good = tmp_path / 'good.yaml'
    he.write_calibration(good, X_TRUE, INTRINSICS)
    path = tmp_path / 'edited.yaml'
    path.write_text(edit(yaml.safe_load(good.read_text())))
    with pytest.raises(he.CalibrationFileError, match=match):
        he.load_calibration(path, INTRINSICS)
    with pytest.raises(he.CalibrationFileError, match='No such file'):
        he.load_calibration(tmp_path / 'absent.yaml')


def test_the_shipped_board_and_simulated_calibration_load():
    import pathlib
    config = pathlib.Path(__file__).resolve().parents[1] / 'config'
    assert he.load_board(config / 'charuco_board.yaml') == SPEC
    X, data = he.load_calibration(config / 'hand_eye_calibration_sim.yaml', INTRINSICS)
    assert np.linalg.norm(X[:3, 3] - (0.0, -0.09, 0.04)) < 3e-3
    assert data['residuals']['views'] >= he.MIN_VIEWS
    with pytest.raises(he.CalibrationFileError, match='marker_length < square_length'):
        he.BoardSpec.from_mapping({'squares': [8, 6], 'square_length': 0.02,
                                   'marker_length': 0.03, 'dictionary': 'DICT_5X5_100'})
    with pytest.raises(he.CalibrationFileError, match='not a cv2.aruco dictionary'):
        he.BoardSpec.from_mapping({'squares': [8, 6], 'square_length': 0.03,
                                   'marker_length': 0.02, 'dictionary': 'DICT_NONE'})


@pytest.mark.parametrize('rpy', [(0.1, -0.2, 0.3), (0.0, 0.0, 0.0), (-3.0, 1.2, 2.9),
                                 (0.0, math.pi / 2, 0.4)])
def test_rpy_from_matrix_inverts_rpy_matrix(rpy):
    R = geometry.rpy_matrix(*rpy)
    assert np.allclose(geometry.rpy_matrix(*geometry.rpy_from_matrix(R)), R, atol=1e-9)


def test_the_tools_truth_lines_and_bad_messages_are_clear():
    tools, views = views_of(planned_cameras(), noise_px=0.1, seed=1)
    lines = tool.format_truth_errors(he.solve(tools, views, INTRINSICS), X_TRUE)
    assert len(lines) >= 5 and all(' mm, ' in line for line in lines[1:])
    from types import SimpleNamespace as Msg
    image = Msg(encoding='mono16', width=4, height=2, step=8, data=bytes(16))
    with pytest.raises(he.CalibrationError, match='/camera/color/image_raw: .*mono16'):
        tool._grey(image)
    pose = Msg(position=Msg(x=0.0, y=0.0, z=0.0), orientation=Msg(x=0.0, y=0.0, z=0.0, w=0.0))
    with pytest.raises(he.CalibrationError, match='bad pose on /sim/truth camera_mount'):
        tool._matrix(pose, '/sim/truth camera_mount')
