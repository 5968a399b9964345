"""The paper's contact tracking pipeline on synthesised frames with known answers."""

import math

import numpy as np
import pytest

from vial_tactile.pipeline import (
    contact_regions, ContactTracker, difference_image, FrameError, NoContactError,
    NoReferenceError, normalise, region_ends, region_from_polygon, threshold, TrackerParams)

H, W = 240, 320
# TACTO's DIGIT pixel noise (std 7 of 255), as the simulated sensor has.
NOISE_STD = 7.0


def _background():
    """Return a float (H, W, 3) background with a smooth colour gradient, like a DIGIT's."""
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([110.0 + 40.0 * x / W, 140.0 - 30.0 * y / H, 125.0 + 20.0 * (x + y) / (W + H)],
                    axis=-1)


def _noisy(image, rng):
    """Return ``image`` plus Gaussian pixel noise, rounded to uint8."""
    return np.clip(np.rint(image + rng.normal(0.0, NOISE_STD, image.shape)), 0, 255).astype(
        np.uint8)


def _disc(image, cx, cy, radius, add=70.0):
    """Return a copy of ``image`` with a filled disc brightened by ``add`` grey levels."""
    y, x = np.mgrid[0:H, 0:W]
    out = image.copy()
    out[(x - cx) ** 2 + (y - cy) ** 2 <= radius ** 2] += add
    return out


def _band(image, x0, x1, y0, y1, add=70.0):
    """Return a copy of ``image`` with rows y0..y1 of columns x0..x1 brightened: a vial's
    pressed band, its ends at rows y0 and y1 (on the border when 0 or H - 1)."""
    out = image.copy()
    out[y0:y1 + 1, x0:x1 + 1] += add
    return out


@pytest.fixture
def rng():
    """Return a seeded generator so that every test sees the same noise."""
    return np.random.default_rng(20240501)


@pytest.fixture
def tracker(rng):
    """Return a tracker with five contact-free references."""
    tr = ContactTracker()
    bg = _background()
    tr.set_references([_noisy(bg, rng) for _ in range(5)])
    return tr


# --- the steps on tiny arrays, hand-computed -----------------------------------------------

def test_difference_image_mean_over_references_and_channels():
    frame = np.full((1, 2, 3), 10, dtype=np.uint8)
    ref_a = np.array([[[13, 10, 10], [10, 10, 10]]], dtype=np.uint8)
    ref_b = np.array([[[10, 4, 10], [16, 16, 16]]], dtype=np.uint8)
    # Pixel 0: ref_a differs by (3, 0, 0) -> 1, ref_b by (0, 6, 0) -> 2; mean 1.5.
    # Pixel 1: ref_a 0, ref_b (6, 6, 6) -> 6; mean 3.
    delta = difference_image(frame, [ref_a, ref_b])
    assert delta.dtype == np.float32
    assert delta.shape == (1, 2)
    np.testing.assert_allclose(delta, [[1.5, 3.0]], rtol=1e-6)


def test_difference_image_is_absolute_without_uint8_wraparound():
    frame = np.zeros((2, 2, 3), dtype=np.uint8)
    ref = np.full((2, 2, 3), 255, dtype=np.uint8)
    np.testing.assert_allclose(difference_image(frame, [ref]), 255.0)
    np.testing.assert_allclose(difference_image(ref, [frame]), 255.0)


def test_difference_image_takes_a_stacked_array_of_references():
    frame = np.full((2, 3, 3), 100, dtype=np.uint8)
    refs = np.stack([np.full((2, 3, 3), v, dtype=np.uint8) for v in (90, 120)])
    np.testing.assert_allclose(difference_image(frame, refs), 15.0)


def test_normalise_hand_values():
    delta = np.array([[0.0, 5.0], [10.0, 2.5]])
    np.testing.assert_allclose(normalise(delta), [[0.0, 0.5], [1.0, 0.25]])
    np.testing.assert_allclose(normalise(delta + 7.0), [[0.0, 0.5], [1.0, 0.25]])


def test_normalise_flat_image_is_all_zeros():
    out = normalise(np.full((3, 4), 42.0))
    assert out.shape == (3, 4)
    assert not out.any()


def test_normalise_stretches_pure_noise_to_the_full_range(rng):
    # Why the tracker needs its floor on max(delta): min-max normalisation cannot tell noise
    # from contact, a noise-only difference image spans [0, 1] like any other.
    bg = _background()
    delta = difference_image(_noisy(bg, rng), [_noisy(bg, rng) for _ in range(3)])
    out = normalise(delta)
    assert out.min() == 0.0
    assert out.max() == 1.0


def test_threshold_is_inclusive_and_binary():
    delta_hat = np.array([[0.0, 0.49, 0.5, 1.0]])
    out = threshold(delta_hat, 0.5)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, [[0, 0, 1, 1]])
    np.testing.assert_array_equal(threshold(delta_hat, 0.0), [[1, 1, 1, 1]])
    np.testing.assert_array_equal(threshold(delta_hat, 1.0), [[0, 0, 0, 1]])


@pytest.mark.parametrize('t', [-0.1, 1.1])
def test_threshold_outside_unit_range_refused(t):
    with pytest.raises(ValueError, match='threshold'):
        threshold(np.zeros((2, 2)), t)


# --- regions -------------------------------------------------------------------------------

def test_vertex_mean_centre_of_a_known_polygon_differs_from_area_centroid():
    # A 10 x 10 square with five extra vertices along its bottom edge (y = 0): the vertex
    # mean is pulled to that edge, the area centroid is not.
    polygon = [(0, 0), (2, 0), (4, 0), (6, 0), (8, 0), (10, 0), (10, 10), (0, 10)]
    region = region_from_polygon(np.array(polygon, dtype=np.int32))
    assert region.area == pytest.approx(100.0)
    assert region.centre == pytest.approx((40.0 / 8.0, 20.0 / 8.0))
    assert region.area_centroid == pytest.approx((5.0, 5.0))


def test_green_area_of_a_triangle():
    region = region_from_polygon(np.array([(0, 0), (30, 0), (0, 20)], dtype=np.int32))
    assert region.area == pytest.approx(300.0)
    assert region.centre == pytest.approx((10.0, 20.0 / 3.0))


def test_contact_regions_drops_small_and_sorts_largest_first():
    binary = np.zeros((60, 80), dtype=np.uint8)
    binary[5:15, 5:15] = 1     # 9 x 9 polygon through border pixel centres: area 81
    binary[30:55, 30:70] = 1   # 24 x 39: area 936
    binary[2, 70] = 1          # one pixel: area 0
    regions = contact_regions(binary, min_area=50.0)
    assert [r.area for r in regions] == [pytest.approx(936.0), pytest.approx(81.0)]
    assert regions[0].centre == pytest.approx((49.5, 42.0))
    assert contact_regions(binary, min_area=100.0)[0].area == pytest.approx(936.0)
    assert len(contact_regions(binary, min_area=100.0)) == 1


def test_contact_region_of_a_ring_is_one_region():
    # RETR_EXTERNAL: a contact with a hole (a ring) is one region, its hole not another.
    y, x = np.mgrid[0:100, 0:100]
    r2 = (x - 50) ** 2 + (y - 50) ** 2
    binary = ((r2 <= 40 ** 2) & (r2 >= 20 ** 2)).astype(np.uint8)
    regions = contact_regions(binary, min_area=10.0)
    assert len(regions) == 1
    assert regions[0].centre == pytest.approx((50.0, 50.0), abs=0.5)


@pytest.mark.parametrize('tilt_deg', [-30.0, 0.0, 10.0, 15.0, 45.0, 80.0])
def test_tilt_of_a_rotated_ellipse(tilt_deg):
    # Semi-axes 80 px (long) and 25 px; the long axis turned tilt_deg from image y with its
    # upper end towards +x: along-axis unit vector (sin t, -cos t) in (x, y-down) pixels.
    t = math.radians(tilt_deg)
    y, x = np.mgrid[0:H, 0:W].astype(float)
    dx, dy = x - 160.0, y - 120.0
    along = dx * math.sin(t) - dy * math.cos(t)
    across = dx * math.cos(t) + dy * math.sin(t)
    binary = ((along / 80.0) ** 2 + (across / 25.0) ** 2 <= 1.0).astype(np.uint8)
    (region,) = contact_regions(binary, min_area=50.0)
    assert math.degrees(region.tilt) == pytest.approx(tilt_deg, abs=2.0)
    assert region.centre == pytest.approx((160.0, 120.0), abs=1.0)


# --- the tracker on frames -----------------------------------------------------------------

def test_disc_area_and_centre(tracker, rng):
    cx, cy, radius = 200.0, 110.0, 50
    result = tracker.process(_noisy(_disc(_background(), cx, cy, radius), rng))
    assert result.in_contact
    assert result.region_count == 1
    assert result.area == pytest.approx(math.pi * radius ** 2, rel=0.03)
    assert result.centre_px == pytest.approx((cx, cy), abs=1.0)
    assert result.position_normalized == pytest.approx(cx / (W - 1), abs=1.0 / (W - 1))
    assert result.deviation is None
    assert result.peak_delta > tracker.params.min_peak_delta


def test_two_regions_largest_chosen(tracker, rng):
    image = _disc(_disc(_background(), 80.0, 120.0, 45), 250.0, 60.0, 25)
    result = tracker.process(_noisy(image, rng))
    assert result.region_count == 2
    assert result.centre_px == pytest.approx((80.0, 120.0), abs=1.0)
    assert result.area == pytest.approx(math.pi * 45 ** 2, rel=0.03)
    assert result.regions[1].centre == pytest.approx((250.0, 60.0), abs=1.0)
    assert result.regions[0].area > result.regions[1].area


def test_noise_only_is_no_contact(tracker, rng):
    for _ in range(5):
        result = tracker.process(_noisy(_background(), rng))
        assert not result.in_contact
        assert result.position_normalized is None
        assert result.tilt is None
        assert result.region_count == 0
        assert result.area == 0.0
        assert result.peak_delta < tracker.params.min_peak_delta


def test_floor_on_peak_delta_is_what_rejects_noise(rng):
    # With the area filter off, the paper's steps alone find "contact" in pure noise (the
    # normalisation stretches it to [0, 1] and the threshold keeps its brightest specks);
    # the floor on max(delta) refuses it.
    bg = _background()
    refs = [_noisy(bg, rng) for _ in range(5)]
    frame = _noisy(bg, rng)
    paper_only = ContactTracker(TrackerParams(min_area=0.0, min_peak_delta=0.0))
    paper_only.set_references(refs)
    assert paper_only.process(frame).in_contact
    guarded = ContactTracker(TrackerParams(min_area=0.0))
    guarded.set_references(refs)
    assert not guarded.process(frame).in_contact


def test_position_is_normalised_from_the_left_edge(tracker, rng):
    left = tracker.process(_noisy(_disc(_background(), 40.0, 120.0, 30), rng))
    right = tracker.process(_noisy(_disc(_background(), W - 41.0, 120.0, 30), rng))
    assert left.position_normalized == pytest.approx(40.0 / (W - 1), abs=0.005)
    assert right.position_normalized == pytest.approx((W - 41.0) / (W - 1), abs=0.005)


def test_neutral_now_and_deviation(tracker, rng):
    with pytest.raises(NoContactError, match='no contact'):
        tracker.set_neutral()
    tracker.process(_noisy(_disc(_background(), 150.0, 120.0, 40), rng))
    tracker.set_neutral()
    assert tracker.neutral == pytest.approx(150.0 / (W - 1), abs=0.005)
    moved = tracker.process(_noisy(_disc(_background(), 182.0, 120.0, 40), rng))
    assert moved.deviation == pytest.approx(32.0 / (W - 1), abs=0.005)
    tracker.clear_neutral()
    assert tracker.process(_noisy(_disc(_background(), 182.0, 120.0, 40), rng)).deviation is None


def test_neutral_averaged_over_next_frames(tracker, rng):
    tracker.set_neutral(num_frames=3)
    assert tracker.neutral is None
    tracker.process(_noisy(_background(), rng))  # no contact: not counted
    for cx in (100.0, 110.0, 120.0):
        tracker.process(_noisy(_disc(_background(), cx, 120.0, 40), rng))
    assert tracker.neutral == pytest.approx(110.0 / (W - 1), abs=0.005)
    result = tracker.process(_noisy(_disc(_background(), 110.0, 120.0, 40), rng))
    assert result.deviation == pytest.approx(0.0, abs=0.005)


def test_region_ends_inside_and_on_the_border():
    binary = np.zeros((H, W), np.uint8)
    binary[40:H, 150:171] = 1                     # a band from row 40 down off the image
    (band,) = contact_regions(binary, 50.0)
    assert region_ends(band, H) == (40.0, None)
    binary[:] = 0
    binary[0:200, 150:171] = 1                    # cut by the top border, ends at row 199
    (band,) = contact_regions(binary, 50.0)
    assert region_ends(band, H) == (None, 199.0)


def test_slip_follows_the_end_of_a_band_and_not_its_centre_across(tracker, rng):
    # A vial's band from row 40 down to the bottom border, as the DIGIT grasp images its top
    # edge: pushed up 6 px, the end moves 6 px, the position across does not move at all.
    bg = _background()
    tracker.process(_noisy(_band(bg, 150, 170, 40, H - 1), rng))
    tracker.set_neutral()
    assert tracker.neutral_ends == (40.0, None)
    still = tracker.process(_noisy(_band(bg, 150, 170, 40, H - 1), rng))
    assert still.slip == pytest.approx(0.0, abs=1e-9)
    pushed = tracker.process(_noisy(_band(bg, 150, 170, 34, H - 1), rng))
    assert pushed.slip == pytest.approx(-6.0 / (W - 1), abs=1e-9)
    assert pushed.deviation == pytest.approx(0.0, abs=0.002)
    # Pushed past the top border: the slip counts to the border, a lower bound (40 px).
    gone = tracker.process(_noisy(_band(bg, 150, 170, 0, H - 1), rng))
    assert gone.slip == pytest.approx(-40.0 / (W - 1), abs=1e-9)


def test_slip_of_a_disc_is_its_shift_down_the_image(tracker, rng):
    # Both ends inside: the mean of their shifts, the region's shift along y.
    tracker.set_neutral(num_frames=2)
    for _ in range(2):
        tracker.process(_noisy(_disc(_background(), 150.0, 120.0, 40), rng))
    top, bottom = tracker.neutral_ends
    assert top == pytest.approx(80.0, abs=1.0) and bottom == pytest.approx(160.0, abs=1.0)
    moved = tracker.process(_noisy(_disc(_background(), 150.0, 130.0, 40), rng))
    assert moved.slip == pytest.approx(10.0 / (W - 1), abs=1.0 / (W - 1))


def test_no_slip_for_a_band_across_the_whole_sensor_or_without_neutral(tracker, rng):
    bg = _background()
    first = tracker.process(_noisy(_band(bg, 150, 170, 0, H - 1), rng))
    assert first.slip is None                      # no neutral yet
    tracker.set_neutral()
    assert tracker.neutral_ends == (None, None)
    assert tracker.process(_noisy(_band(bg, 150, 170, 0, H - 1), rng)).slip is None
    assert tracker.process(_noisy(bg, rng)).slip is None     # no contact


def test_references_are_copied(rng):
    bg = _background()
    refs = [_noisy(bg, rng) for _ in range(3)]
    tracker = ContactTracker()
    tracker.set_references(refs)
    for ref in refs:
        ref[:] = 0
    assert not tracker.process(_noisy(bg, rng)).in_contact


# --- bad input -----------------------------------------------------------------------------

def test_frame_before_references_refused(rng):
    with pytest.raises(NoReferenceError, match='set_references'):
        ContactTracker().process(_noisy(_background(), rng))


@pytest.mark.parametrize('frame, match', [
    (np.zeros((H, W - 1, 3), np.uint8), 'shape'),
    (np.zeros((W, H, 3), np.uint8), 'shape'),
    (np.zeros((H, W, 3), np.float32), 'uint8'),
    (np.zeros((H, W, 3), np.uint16), 'uint8'),
    (np.zeros((H, W), np.uint8), r'\(H, W, 3\)'),
    (np.zeros((H, W, 4), np.uint8), r'\(H, W, 3\)'),
    (np.zeros((H, W, 1), np.uint8), r'\(H, W, 3\)'),
    ([[0, 0, 0]], 'numpy array'),
])
def test_bad_frames_refused(tracker, frame, match):
    with pytest.raises(FrameError, match=match):
        tracker.process(frame)


def test_empty_references_refused():
    with pytest.raises(NoReferenceError):
        ContactTracker().set_references([])


def test_mixed_reference_sizes_refused():
    refs = [np.zeros((H, W, 3), np.uint8), np.zeros((H, W - 2, 3), np.uint8)]
    with pytest.raises(FrameError, match='one size'):
        ContactTracker().set_references(refs)


def test_bad_reference_dtype_refused():
    with pytest.raises(FrameError, match='reference frame 1'):
        ContactTracker().set_references(
            [np.zeros((H, W, 3), np.uint8), np.zeros((H, W, 3), np.float64)])


def test_difference_image_size_mismatch_refused():
    with pytest.raises(FrameError, match='shape'):
        difference_image(np.zeros((4, 4, 3), np.uint8), [np.zeros((4, 5, 3), np.uint8)])


@pytest.mark.parametrize('kwargs', [
    {'threshold': 1.5}, {'threshold': -0.1}, {'min_area': -1.0}, {'min_peak_delta': -2.0},
    {'threshold': float('nan')},
])
def test_bad_params_refused(kwargs):
    with pytest.raises(ValueError, match='TrackerParams'):
        TrackerParams(**kwargs)


def test_bad_neutral_frame_count_refused(tracker):
    with pytest.raises(ValueError, match='num_frames'):
        tracker.set_neutral(num_frames=-1)
