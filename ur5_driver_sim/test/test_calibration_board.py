"""The ChArUco board of the hand-eye calibration scenario: drawn where the truth says it is."""

import math
import os

# Offscreen rendering needs a headless GL before mujoco is imported (callers may set it).
os.environ.setdefault('MUJOCO_GL', 'egl')

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from ur5_driver_sim import cell_model  # noqa: E402
from ur5_driver_sim.cell import Cell, sample_scene  # noqa: E402
from ur5_driver_sim.scenario import load_scenario, ScenarioError  # noqa: E402
from vial_common.transforms import invert_transform  # noqa: E402


def _board(scenario):
    b = scenario['calibration_board']
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b['dictionary']))
    return cv2.aruco.CharucoBoard(tuple(b['squares']), b['square_length'], b['marker_length'],
                                  dictionary)


@pytest.fixture(scope='module')
def board_cell():
    cell = Cell(load_scenario('hand_eye_calibration'), render=True)
    yield cell
    cell.close()


@pytest.mark.parametrize('seed', [0, 7])
def test_every_corner_is_drawn_where_the_truth_puts_the_board(board_cell, seed):
    truth = board_cell.reset(seed)
    image = cv2.cvtColor(board_cell.render_camera(), cv2.COLOR_RGB2GRAY)
    board = _board(board_cell.scenario)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(image)
    assert ids is not None and len(ids) == 35          # every inner corner of 8 x 6 squares
    objects, pixels = board.matchImagePoints(corners, ids)
    k = board_cell.camera_intrinsics()
    K = np.array([[k['fx'], 0, k['cx']], [0, k['fy'], k['cy']], [0, 0, 1.0]])
    # The true camera (hand-eye error included) sees the board at its true pose.
    T = invert_transform(truth['camera_pose']) @ truth['board_pose']
    projected, _ = cv2.projectPoints(objects.reshape(-1, 3), cv2.Rodrigues(T[:3, :3])[0],
                                     T[:3, 3], K, None)
    error = projected.reshape(-1, 2) - pixels.reshape(-1, 2)
    assert np.sqrt(np.mean(np.sum(error ** 2, axis=1))) < 0.3     # px; measured 0.04-0.16
    assert np.all(np.abs(error.mean(axis=0)) < 0.05)              # no offset of the drawing


def test_the_board_lies_on_the_bench_within_its_ranges_drawn_per_seed(board_cell):
    b = board_cell.scenario['calibration_board']
    poses = [board_cell.reset(seed)['board_pose'] for seed in (0, 1, 2)]
    assert not np.allclose(poses[0], poses[1])
    for T in poses:
        centre = T @ np.array([4 * 0.028, 3 * 0.028, 0.0, 1.0])
        assert b['x_range'][0] <= centre[0] <= b['x_range'][1]
        assert b['y_range'][0] <= centre[1] <= b['y_range'][1]
        assert centre[2] == pytest.approx(b['thickness'])
        assert T[:3, 2] @ np.array([0.0, 0.0, -1.0]) == pytest.approx(1.0)   # z into the board
    assert board_cell.reset(1)['board_pose'] == pytest.approx(poses[1])


def test_the_board_changes_no_rack_scene_and_the_reference_has_none():
    reference = load_scenario('reference')
    with_board = load_scenario('reference', {'calibration_board.enabled': True})
    for seed in (0, 3000, 3017):
        a, b = sample_scene(reference, seed), sample_scene(with_board, seed)
        assert (a.rack_xy, a.rack_yaw, a.rack_height, a.occupied, a.pickup_offset) == \
            (b.rack_xy, b.rack_yaw, b.rack_height, b.occupied, b.pickup_offset)
    assert cell_model.model_assets(reference) == {}
    model = cell_model.compile_model(reference, cell_model.nominal_scene(reference))
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, cell_model.BOARD_BODY) == -1
    cell = Cell(reference, render=False)
    truth = cell.reset(0)
    assert truth['board_pose'] is None
    # The true mount the calibration must find: tool0 -> the true optical frame.
    assert np.allclose(cell.flange_pose() @ truth['camera_mount'], truth['camera_pose'])
    assert not np.allclose(truth['camera_mount'], cell.nominal_camera_extrinsic())


@pytest.mark.parametrize('overrides, match', [
    ({'calibration_board.marker_length': 0.03}, 'marker_length: must be below square_length'),
    ({'calibration_board.squares': [20, 20]}, 'need 200 markers, more than DICT_5X5_100'),
    ({'calibration_board.texture_px_per_m': 500}, r'outside the range'),
    ({'calibration_board.texture_px_per_m': 1000, 'calibration_board.square_length': 0.015,
      'calibration_board.marker_length': 0.01},
     'texels a square'),
    ({'calibration_board.dictionary': 'DICT_APRILTAG_36h11'}, 'is not one of'),
    ({'calibration_board.yaw_range': [0.5, -0.5]}, r'yaw_range: must be \[low, high\]'),
])
def test_a_board_that_cannot_be_drawn_or_detected_is_refused(overrides, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario('hand_eye_calibration', overrides)


def test_the_board_texture_is_the_pattern_inside_its_white_margin():
    s = load_scenario('hand_eye_calibration')
    png = np.frombuffer(cell_model.board_texture_png(s), dtype=np.uint8)
    image = cv2.imdecode(png, cv2.IMREAD_GRAYSCALE)
    b = s['calibration_board']
    w, h = cell_model.board_size(s)
    assert image.shape == (round(h * b['texture_px_per_m']), round(w * b['texture_px_per_m']))
    margin = round(b['margin'] * b['texture_px_per_m'])
    assert image[:margin].min() == 255 and image[:, -margin:].min() == 255
    assert image[margin + 5, margin + 5] == 0     # the pattern starts with a black square
    assert math.isclose(w, 8 * 0.028 + 0.02) and math.isclose(h, 6 * 0.028 + 0.02)
