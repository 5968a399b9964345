"""digit_frames: the DIGIT frame layout, the settings and the serial choice (no ROS graph)."""

import pathlib

import cv2
import numpy as np
import pytest
import yaml

from vial_tactile import digit_frames
from vial_tactile.digit_frames import FrameError, to_sim_layout

CONFIG = pathlib.Path(__file__).resolve().parents[1] / 'config' / 'digit_driver.yaml'


def _raw(height=240, width=320):
    """An asymmetric BGR sensor frame: every pixel and channel tells where it came from."""
    rows, cols = np.mgrid[0:height, 0:width]
    raw = np.empty((height, width, 3), np.uint8)
    raw[:, :, 0] = (rows * 7 + cols) % 251          # blue
    raw[:, :, 1] = rows % 256                       # green
    raw[:, :, 2] = cols % 256                       # red
    return raw


def test_the_raw_sensor_frame_keeps_its_layout_and_becomes_rgb():
    raw = _raw()
    rgb = to_sim_layout(raw, 320, 240)
    assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8
    assert rgb.flags['C_CONTIGUOUS']
    np.testing.assert_array_equal(rgb, raw[:, :, ::-1])
    # Red is the column, green the row: no transpose, no flip.
    assert tuple(rgb[0, 319]) == (319 % 256, 0, 319 % 251)
    assert tuple(rgb[239, 0]) == (0, 239, (239 * 7) % 251)


def test_rotate_180_turns_the_frame_and_keeps_its_size():
    raw = _raw()
    rgb = to_sim_layout(raw, 320, 240, rotate_180=True)
    assert rgb.shape == (240, 320, 3) and rgb.flags['C_CONTIGUOUS']
    np.testing.assert_array_equal(rgb, raw[::-1, ::-1, ::-1])
    assert tuple(rgb[0, 0]) == tuple(raw[239, 319, ::-1])


def test_the_librarys_default_frame_is_a_quarter_turn_and_the_wrong_size():
    """digit_interface's get_frame() without transpose: cv2.transpose, then cv2.flip(., 0).
    That is the sensor image turned 90 degrees counter-clockwise, 240 wide: refused."""
    raw = _raw()
    portrait = cv2.flip(cv2.transpose(raw), 0)
    np.testing.assert_array_equal(portrait, np.rot90(raw))
    assert portrait.shape == (320, 240, 3)
    with pytest.raises(FrameError, match=r'frame is 240 x 320 px, expected 320 x 240 px'):
        to_sim_layout(portrait, 320, 240)


@pytest.mark.parametrize('frame, reason', [
    (np.zeros((100, 100, 3), np.uint8), 'frame is 100 x 100 px, expected 320 x 240 px'),
    (np.zeros((240, 320), np.uint8), 'frame has shape (240, 320), expected 240 x 320 x 3'),
    (np.zeros((240, 320, 4), np.uint8), 'frame has shape (240, 320, 4)'),
    (np.zeros((240, 320, 3), np.float32), 'pixels of type float32, expected uint8'),
    (None, 'frame is a NoneType, not an image array'),
])
def test_a_bad_frame_is_refused_with_its_reason(frame, reason):
    with pytest.raises(FrameError) as info:
        to_sim_layout(frame, 320, 240)
    assert reason in str(info.value)


def test_topic_and_frame_id_are_the_simulated_cells():
    assert digit_frames.topic('left') == '/digit/left/image_raw'
    assert digit_frames.frame_id('right') == 'digit_right'


def test_settings_give_the_stream_size_or_name_the_bad_parameter():
    assert digit_frames.check_settings('left', 'QVGA', 60.0, 15, 2.0) == (320, 240)
    assert digit_frames.check_settings('right', 'QVGA', 30.0, 0, 2.0) == (320, 240)
    assert digit_frames.check_settings('right', 'VGA', 15.0, 7, 2.0) == (640, 480)
    for args, word in [(('', 'QVGA', 60.0, 15, 2.0), 'side'),
                       (('top', 'QVGA', 60.0, 15, 2.0), 'side'),
                       (('left', 'HD', 60.0, 15, 2.0), 'resolution'),
                       (('left', 'QVGA', 45.0, 15, 2.0), 'rate must be one of 60, 30 Hz'),
                       (('left', 'VGA', 60.0, 15, 2.0), 'rate must be one of 30, 15 Hz'),
                       (('left', 'QVGA', 60.0, 16, 2.0), 'intensity'),
                       (('left', 'QVGA', 60.0, -1, 2.0), 'intensity'),
                       (('left', 'QVGA', 60.0, True, 2.0), 'intensity'),
                       (('left', 'QVGA', 60.0, 15, 0.0), 'reconnect_period')]:
        with pytest.raises(ValueError, match=word):
            digit_frames.check_settings(*args)


def test_the_serial_choice_names_what_is_connected_and_what_to_do():
    assert digit_frames.choose_serial('D20001', ['D20002', 'D20001']) == 'D20001'
    assert digit_frames.choose_serial('', ['D20002']) == 'D20002'
    with pytest.raises(LookupError) as info:
        digit_frames.choose_serial('D20001', ['D20002', 'D20003'])
    assert str(info.value) == ('DIGIT D20001 is not connected (connected DIGITs: D20002, '
                               'D20003): plug it in, or set the parameter serial to one of '
                               'those')
    with pytest.raises(LookupError, match=r'DIGIT D20001 is not connected \(connected DIGITs: '
                       r'none\)'):
        digit_frames.choose_serial('D20001', [])
    with pytest.raises(LookupError, match='no DIGIT is connected: plug one in'):
        digit_frames.choose_serial('', [])
    with pytest.raises(LookupError, match=r'serial is empty but 2 DIGITs are connected '
                       r'\(D20001, D20002\): set the parameter serial'):
        digit_frames.choose_serial('', ['D20001', 'D20002'])


def test_the_config_file_holds_the_node_defaults_for_both_sides():
    from vial_tactile.digit_driver import PARAMETERS
    config = yaml.safe_load(CONFIG.read_text())
    assert set(config) == {'digit_driver_left', 'digit_driver_right'}
    for node, side in (('digit_driver_left', 'left'), ('digit_driver_right', 'right')):
        values = config[node]['ros__parameters']
        assert set(values) == set(PARAMETERS), node
        assert values['side'] == side
        for name, (default, _, _) in PARAMETERS.items():
            if name != 'side':
                assert values[name] == default, (node, name)
