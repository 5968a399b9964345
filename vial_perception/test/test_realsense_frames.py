"""realsense_frames: camera_info from intrinsics, frame checks, stamps, decimation (no ROS)."""

import pathlib

import numpy as np
import pytest
import yaml

from vial_perception import realsense_frames as frames

CONFIG = pathlib.Path(__file__).resolve().parents[1] / 'config' / 'realsense_camera.yaml'


def test_camera_info_is_filled_as_realsense_ros_fills_it():
    info = frames.camera_info_fields(640, 480, 615.1, 615.3, 321.4, 238.9,
                                     'inverse_brown_conrady', [0.1, -0.2, 0.001, 0.002, 0.03])
    assert (info['width'], info['height']) == (640, 480)
    assert info['distortion_model'] == 'plumb_bob'
    assert info['d'] == pytest.approx([0.1, -0.2, 0.001, 0.002, 0.03])
    assert info['k'] == [615.1, 0.0, 321.4, 0.0, 615.3, 238.9, 0.0, 0.0, 1.0]
    assert info['r'] == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    assert info['p'] == [615.1, 0.0, 321.4, 0.0, 0.0, 615.3, 238.9, 0.0, 0.0, 0.0, 1.0, 0.0]
    assert all(type(v) is float for v in info['k'] + info['d'] + info['p'])


def test_kannala_brandt_is_equidistant_with_four_coefficients():
    info = frames.camera_info_fields(848, 800, 286.0, 286.1, 421.0, 399.0, 'kannala_brandt4',
                                     [-0.01, 0.04, -0.04, 0.007, 0.0])
    assert info['distortion_model'] == 'equidistant'
    assert info['d'] == pytest.approx([-0.01, 0.04, -0.04, 0.007])
    for model in ('none', 'brown_conrady', 'modified_brown_conrady'):
        info = frames.camera_info_fields(640, 480, 600, 600, 320, 240, model, [0.0] * 5)
        assert info['distortion_model'] == 'plumb_bob' and info['d'] == [0.0] * 5


def test_the_simulated_camera_info_has_the_same_shape():
    """The bridge's CameraInfo (ur5_bridge._publish_camera) for zero distortion."""
    info = frames.camera_info_fields(640, 480, 615.0, 615.0, 320.0, 240.0,
                                     'inverse_brown_conrady', [0.0] * 5)
    assert info['distortion_model'] == 'plumb_bob' and info['d'] == [0.0] * 5
    assert info['p'][:4] == [615.0, 0.0, 320.0, 0.0] and info['p'][8:] == [0.0, 0.0, 1.0, 0.0]


@pytest.mark.parametrize('fx, coeffs', [(0.0, [0.0] * 5), (float('nan'), [0.0] * 5),
                                        (600.0, [0.0, float('inf'), 0, 0, 0])])
def test_intrinsics_that_are_no_camera_are_refused(fx, coeffs):
    with pytest.raises(ValueError, match='device intrinsics are not a camera'):
        frames.camera_info_fields(640, 480, fx, 600.0, 320, 240, 'none', coeffs)


def test_a_colour_frame_is_checked_and_kept_as_it_is():
    rows, cols = np.mgrid[0:480, 0:640]
    rgb = np.stack([cols % 256, rows % 256, (rows + cols) % 256], axis=2).astype(np.uint8)
    out = frames.check_color_frame(rgb, 640, 480)
    np.testing.assert_array_equal(out, rgb)
    assert out.flags['C_CONTIGUOUS']
    # A non-contiguous view (a strided buffer) comes out contiguous, same pixels.
    view = np.zeros((480, 1280, 3), np.uint8)[:, ::2]
    assert frames.check_color_frame(view, 640, 480).flags['C_CONTIGUOUS']


@pytest.mark.parametrize('pixels, reason', [
    (np.zeros((480, 640, 3), np.uint8)[:240], 'frame is 640 x 240 px, expected 640 x 480 px'),
    (np.zeros((480, 640), np.uint16), 'pixels of type uint16'),
    (np.zeros((480, 640, 4), np.uint8), 'frame has shape (480, 640, 4)'),
    (b'\x00' * 10, 'frame data is a bytes, not an image array'),
])
def test_a_bad_frame_is_refused_with_its_reason(pixels, reason):
    with pytest.raises(frames.FrameError) as info:
        frames.check_color_frame(pixels, 640, 480)
    assert reason in str(info.value)


def test_stamps_come_from_the_device_only_on_the_system_clock():
    arrival = 1.8e9
    assert frames.frame_stamp(arrival * 1e3 - 40.0, 'global_time', arrival) == \
        pytest.approx((arrival - 0.04, 'device'))
    assert frames.frame_stamp(arrival * 1e3 - 5.0, 'system_time', arrival)[1] == 'device'
    # The camera's own clock (ms since it powered up), or a host clock far off: arrival.
    assert frames.frame_stamp(123456.0, 'hardware_clock', arrival) == (arrival, 'arrival')
    assert frames.frame_stamp(arrival * 1e3 - 5000.0, 'global_time', arrival) == \
        (arrival, 'arrival')


def test_the_decimator_publishes_every_sixth_frame_of_30_hz_at_5_hz():
    d = frames.Decimator(5.0, 30)
    picked = [k for k in range(60) if d.due(100.0 + k / 30.0 + 0.001 * ((-1) ** k))]
    assert picked == list(range(0, 60, 6))
    # A gap (no frames for a while) does not make a burst afterwards.
    assert d.due(200.0) and not d.due(200.0 + 1 / 30) and d.due(200.2)
    d.reset()
    assert d.due(150.0)


def test_publish_rate_0_or_above_fps_publishes_every_frame():
    for rate in (0.0, 30.0, 60.0):
        d = frames.Decimator(rate, 30)
        assert all(d.due(k / 30.0) for k in range(10))


def test_serials_are_normalised_and_chosen_with_a_clear_reason():
    assert frames.normalise_serial(831612073525) == '831612073525'
    assert frames.normalise_serial('_831612073525') == '831612073525'
    assert frames.normalise_serial(' 0123 ') == '0123' and frames.normalise_serial('') == ''
    with pytest.raises(ValueError, match='serial must be a string'):
        frames.normalise_serial(1.5)
    # -p serial:=012345678901 (a leading 0) arrives as a float: told to quote it.
    with pytest.raises(ValueError, match=r'got 12345678901.0 \(quote it'):
        frames.normalise_serial(12345678901.0)
    connected = [('111', 'Intel RealSense D415'), ('222', 'Intel RealSense D435')]
    assert frames.choose_serial('222', connected) == '222'
    assert frames.choose_serial('', connected[:1]) == '111'
    with pytest.raises(LookupError) as info:
        frames.choose_serial('333', connected)
    assert str(info.value) == (
        'RealSense 333 is not connected (connected RealSense devices: 111 (Intel RealSense '
        'D415), 222 (Intel RealSense D435)): plug it in, or set the parameter serial to one '
        'of those')
    with pytest.raises(LookupError, match='no RealSense device is connected'):
        frames.choose_serial('', [])
    with pytest.raises(LookupError, match='serial is empty but 2 RealSense devices'):
        frames.choose_serial('', connected)


def test_settings_out_of_range_name_the_parameter():
    frames.check_settings(640, 480, 30, 5.0, 2.0, 2.0)
    for args, word in [((640, 1, 30, 5.0, 2.0, 2.0), 'width and height'),
                       ((640, 480, 0, 5.0, 2.0, 2.0), 'fps'),
                       ((640, 480, 30, -1.0, 2.0, 2.0), 'publish_rate'),
                       ((640, 480, 30, 5.0, 0.0, 2.0), 'frame_timeout'),
                       ((640, 480, 30, 5.0, 2.0, float('nan')), 'reconnect_period')]:
        with pytest.raises(ValueError, match=word):
            frames.check_settings(*args)


def test_the_config_file_holds_the_node_defaults():
    from vial_perception.realsense_camera import PARAMETERS
    values = yaml.safe_load(CONFIG.read_text())['realsense_camera']['ros__parameters']
    assert values == {name: default for name, (default, _, _) in PARAMETERS.items()}
