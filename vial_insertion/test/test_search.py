"""Tests of the bounded slot search against the paper's equation (pure Python, no ROS)."""

import math

import pytest

from vial_insertion import search

S = 0.0025  # the paper's spacing (m), typed again so a typo in the module cannot test itself
R = (0.4125, -0.1375)  # an off-origin target, so r is really added

# The paper's t = r + S * e on the edge max(|e_x|, |e_y|) == E, written out by hand, each ring
# in the module's documented order: nearest first, ties counter-clockwise from +x.
RING_1 = [(1, 0), (0, 1), (-1, 0), (0, -1),
          (1, 1), (-1, 1), (-1, -1), (1, -1)]
RING_2 = [(2, 0), (0, 2), (-2, 0), (0, -2),
          (2, 1), (1, 2), (-1, 2), (-2, 1), (-2, -1), (-1, -2), (1, -2), (2, -1),
          (2, 2), (-2, 2), (-2, -2), (2, -2)]
RING_3 = [(3, 0), (0, 3), (-3, 0), (0, -3),
          (3, 1), (1, 3), (-1, 3), (-3, 1), (-3, -1), (-1, -3), (1, -3), (3, -1),
          (3, 2), (2, 3), (-2, 3), (-3, 2), (-3, -2), (-2, -3), (2, -3), (3, -2),
          (3, 3), (-3, 3), (-3, -3), (3, -3)]

STRATEGY_NAMES = ['envelope', 'coarse_to_fine']


def _indices(points):
    """Return the lattice indices of the points, in order."""
    return [(p.e_x, p.e_y) for p in points]


def _box(half_cells_x, half_cells_y):
    """Return bounds (r_w, r_h) whose half-extents are the given multiples of S."""
    return (2.0 * half_cells_x * S, 2.0 * half_cells_y * S)


def test_hand_written_rings_are_the_edges_of_the_envelopes():
    # Guards the hand-typed tables themselves: 8, 16, 24 distinct points on each edge.
    for envelope, ring in ((1, RING_1), (2, RING_2), (3, RING_3)):
        assert len(ring) == 8 * envelope == len(set(ring))
        assert all(max(abs(a), abs(b)) == envelope for a, b in ring)


def test_envelopes_one_to_three_match_the_paper_equation():
    # Half-extent 3.5 S: envelopes 1..3 wholly inside, envelope 4 wholly outside.
    points = search.envelope_points(R, S, _box(3.5, 3.5))
    assert _indices(points) == RING_1 + RING_2 + RING_3
    for p in points:
        assert p.x == pytest.approx(R[0] + S * p.e_x, abs=1e-12)
        assert p.y == pytest.approx(R[1] + S * p.e_y, abs=1e-12)
        assert p.envelope == max(abs(p.e_x), abs(p.e_y))
        assert p.level == 0


def test_first_envelope_alone_is_the_eight_neighbours_of_r():
    points = search.envelope_points(R, S, _box(1.5, 1.5))
    assert _indices(points) == RING_1
    assert {(round(p.x, 6), round(p.y, 6)) for p in points} == {
        (0.41, -0.14), (0.41, -0.1375), (0.41, -0.135), (0.4125, -0.14),
        (0.4125, -0.135), (0.415, -0.14), (0.415, -0.1375), (0.415, -0.135)}


def test_tried_points_are_skipped_by_index_and_by_position():
    tried_positions = [
        (R[0] + S * 1 + 0.4 * S, R[1] - 0.3 * S),   # lands in the cell of (1, 0)
        (R[0] - S * 2, R[1] + S * 2 + 0.49 * S),     # cell of (-2, 2)
    ]
    tried_point = search.SearchPoint(R[0], R[1] + 3 * S, 0, 3, 3)  # matched by position
    points = search.envelope_points(
        R, S, _box(3.5, 3.5), tried=tried_positions + [tried_point], tried_e=[(3, -3), (0, -1)])
    expected = [e for e in RING_1 + RING_2 + RING_3
                if e not in {(1, 0), (-2, 2), (0, 3), (3, -3), (0, -1)}]
    assert _indices(points) == expected


def test_tried_position_half_way_between_two_points_rules_out_neither():
    half_way = (R[0] + 1.5 * S, R[1])
    points = search.envelope_points(R, S, _box(2.5, 2.5), tried=[half_way])
    assert _indices(points) == RING_1 + RING_2


def test_tried_far_outside_changes_nothing():
    points = search.envelope_points(R, S, _box(1.5, 1.5), tried=[(5.0, 5.0)], tried_e=[(9, 9)])
    assert _indices(points) == RING_1


def test_bounds_cut_an_envelope_partially():
    # Half-extents 2.5 S by 1.5 S: ring 2 keeps only its |e_y| <= 1 part (x-edges).
    points = search.envelope_points(R, S, _box(2.5, 1.5))
    assert _indices(points) == RING_1 + [(2, 0), (-2, 0), (2, 1), (-2, 1), (-2, -1), (2, -1)]
    for p in points:
        assert abs(p.x - R[0]) < 2.5 * S and abs(p.y - R[1]) < 1.5 * S


def test_narrow_bounds_keep_a_single_row():
    points = search.envelope_points(R, S, _box(3.5, 0.5))
    assert _indices(points) == [(1, 0), (-1, 0), (2, 0), (-2, 0), (3, 0), (-3, 0)]


def test_point_exactly_on_the_bound_is_excluded():
    # Half-extent exactly 3 S: the e = +-3 points sit on the bound (a neighbour's centre when
    # bounds come from neighbours) and are dropped, so envelope 3 lies wholly outside.
    for bounds in (_box(3.0, 3.0), (0.015, 0.015)):  # 0.015 = 2 * 3 * 2.5 mm, typed
        points = search.envelope_points(R, S, bounds)
        assert max(p.envelope for p in points) == 2
        assert _indices(points) == RING_1 + RING_2


def test_stops_exactly_when_the_envelope_lies_wholly_outside():
    # A hair inside 3 S keeps envelope 3 and nothing more; a hair outside drops it.
    inside = search.envelope_points(R, S, _box(3.0 + 1e-6, 3.0 + 1e-6))
    assert _indices(inside) == RING_1 + RING_2 + RING_3
    outside = search.envelope_points(R, S, _box(3.0 - 1e-6, 3.0 - 1e-6))
    assert _indices(outside) == RING_1 + RING_2
    # Only one axis reaching envelope 3 keeps the search going up to it.
    one_axis = search.envelope_points(R, S, _box(3.2, 0.8))
    assert max(p.envelope for p in one_axis) == 3
    assert {abs(p.e_y) for p in one_axis} == {0}


def test_zero_bounds_and_bounds_below_one_step_give_no_point():
    assert search.envelope_points(R, S, (0.0, 0.0)) == []
    assert search.envelope_points(R, S, (0.0, 1.0)) == []
    assert search.envelope_points(R, S, _box(0.9, 0.9)) == []


def test_all_tried_gives_no_point():
    everything = RING_1 + RING_2
    assert search.envelope_points(R, S, _box(2.5, 2.5), tried_e=everything) == []


def test_max_points_truncates_in_order():
    points = search.envelope_points(R, S, _box(3.5, 3.5), max_points=10)
    assert _indices(points) == (RING_1 + RING_2)[:10]


@pytest.mark.parametrize('strategy', STRATEGY_NAMES)
@pytest.mark.parametrize('halves', [(3.5, 3.5), (2.5, 1.5), (8.0, 8.0), (7.3, 2.1), (1.2, 6.6)])
def test_points_inside_distinct_and_never_the_centre(strategy, halves):
    bounds = _box(*halves)
    points = search.envelope_points(R, S, bounds, strategy=strategy)
    indices = _indices(points)
    assert len(indices) == len(set(indices))
    assert (0, 0) not in indices
    for p in points:
        assert abs(p.x - R[0]) < bounds[0] / 2.0 and abs(p.y - R[1]) < bounds[1] / 2.0
    # Every lattice point strictly inside the bounds is visited, by either strategy.
    nx, ny = (math.ceil(h - 1e-9) - 1 for h in halves)
    expected = {(a, b) for a in range(-nx, nx + 1) for b in range(-ny, ny + 1)} - {(0, 0)}
    assert set(indices) == expected


def test_coarse_to_fine_goes_outside_in_with_halving_spacing():
    # Half-extent 8 S (neighbours' centres at 20 mm): indices up to 7, coarsest step 4 S.
    points = search.envelope_points(R, S, _box(8.0, 8.0), strategy='coarse_to_fine')
    assert [p.level for p in points] == sorted(p.level for p in points)
    first_level = [p for p in points if p.level == 0]
    assert _indices(first_level) == [(4 * a, 4 * b) for a, b in RING_1]
    for level, step in ((1, 2), (2, 1)):
        ring = [p for p in points if p.level == level]
        assert all(p.e_x % step == 0 and p.e_y % step == 0 for p in ring)
        # Only the points the coarser levels lacked.
        assert not any(p.e_x % (2 * step) == 0 and p.e_y % (2 * step) == 0 for p in ring)
        envelopes = [p.envelope for p in ring]
        assert envelopes == sorted(envelopes, reverse=True)
    assert len(points) == 15 * 15 - 1


def test_coarse_to_fine_skips_tried_points():
    tried = [(R[0] + 4 * S, R[1])]
    points = search.envelope_points(R, S, _box(8.0, 8.0), tried=tried, strategy='coarse_to_fine')
    assert (4, 0) not in _indices(points)
    assert _indices(points)[0] == (0, 4)


def test_a_new_strategy_is_a_registered_function():
    @search.register_strategy('x_axis_only_for_test')
    def x_axis(nx, ny):
        for e in range(1, nx + 1):
            yield e, 0, 0
    try:
        points = search.envelope_points(R, S, _box(3.5, 3.5), strategy='x_axis_only_for_test')
        assert _indices(points) == [(1, 0), (2, 0), (3, 0)]
        with pytest.raises(ValueError, match='already registered'):
            search.register_strategy('envelope')(x_axis)
    finally:
        del search.STRATEGIES['x_axis_only_for_test']
        del search.GEOMETRIES['x_axis_only_for_test']


@pytest.mark.parametrize('kwargs, message', [
    ({'target_xy': (math.nan, 0.0)}, 'target_xy must be finite'),
    ({'target_xy': (0.0, math.inf)}, 'target_xy must be finite'),
    ({'target_xy': (1.0,)}, 'exactly 2'),
    ({'target_xy': 'ab'}, 'numeric'),
    ({'spacing': 0.0}, 'spacing must be finite and > 0'),
    ({'spacing': -S}, 'spacing must be finite and > 0'),
    ({'spacing': math.nan}, 'spacing must be finite and > 0'),
    ({'spacing': None}, 'spacing must be a number'),
    ({'bounds_wh': (-0.01, 0.02)}, 'bounds_wh must be >= 0'),
    ({'bounds_wh': (0.02, -1e-9)}, 'bounds_wh must be >= 0'),
    ({'bounds_wh': (math.inf, 0.02)}, 'bounds_wh must be finite'),
    ({'strategy': 'spiral'}, 'unknown search strategy'),
    ({'strategy': None}, 'unknown search strategy'),
    ({'max_points': -1}, 'max_points must be >= 0'),
    ({'max_points': 2.5}, 'max_points must be an integer'),
    ({'max_points': True}, 'max_points must be an integer'),
    ({'tried': [(0.0, math.nan)]}, r'tried\[0\] must be finite'),
    ({'tried': [0.1]}, r'tried\[0\] must be a pair'),
    ({'tried_e': [(1.0, 0)]}, r'tried_e\[0\] must be a pair of integers'),
    ({'spacing': 1e-9, 'bounds_wh': (1.0, 1.0)}, 'check the units'),
])
def test_bad_input_raises_value_error(kwargs, message):
    args = {'target_xy': R, 'spacing': S, 'bounds_wh': _box(2.5, 2.5)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        search.envelope_points(**args)
    with pytest.raises(ValueError, match=message):
        search.SearchState(**args)


def test_too_fine_a_lattice_is_fine_with_max_points():
    points = search.envelope_points(R, 1e-6, (1.0, 1.0), max_points=3)
    assert _indices(points) == [(1, 0), (0, 1), (-1, 0)]


def test_search_state_hands_out_the_plan_once_and_tracks_tried():
    state = search.SearchState(R, S, _box(2.5, 2.5))
    assert state.next_point().e_x == 1
    state.mark_tried((R[0], R[1] + S + 0.2 * S))  # the (0, 1) cell
    state.mark_tried_e((-1, 0))
    assert _indices(state.remaining()) == [e for e in RING_1 + RING_2
                                           if e not in {(1, 0), (0, 1), (-1, 0)}]
    handed = [state.next_point()]
    while handed[-1] is not None:
        handed.append(state.next_point())
    handed.pop()
    assert _indices(handed) == _indices(state.handed_out)[1:]
    assert len(state.handed_out) == 24 - 2
    assert state.exhausted and state.next_point() is None and state.remaining() == []
    assert {(1, 0), (0, 1), (-1, 0)} <= state.tried_e


def test_search_state_honours_max_points_and_strategy():
    state = search.SearchState(R, S, _box(8.0, 8.0), strategy='coarse_to_fine', max_points=3)
    assert state.strategy == 'coarse_to_fine' and state.target == R
    assert len(state.remaining()) == 3
    points = [state.next_point() for _ in range(3)]
    assert _indices(points) == [(4, 0), (0, 4), (-4, 0)]
    assert state.next_point() is None and state.exhausted


def test_search_state_agrees_with_envelope_points():
    tried = [(R[0] - S, R[1] - S)]
    state = search.SearchState(R, S, _box(3.5, 2.5), tried=tried)
    expected = search.envelope_points(R, S, _box(3.5, 2.5), tried=tried)
    got = []
    while (point := state.next_point()) is not None:
        got.append(point)
    assert got == expected


# The triangular lattice (beyond the paper) ------------------------------------------------

H = 0.003      # a triangular spacing: sqrt(3) times a 1.75 mm capture radius is 3.03 mm
# Ring 1 by hand: the six neighbours at S, counter-clockwise from +x, as axial (q, s) with
# offset (q + s / 2, s sqrt(3) / 2) S.
HEX_RING_1 = [(1, 0), (0, 1), (-1, 1), (-1, 0), (0, -1), (1, -1)]
HEX_RING_1_XY = [(1.0, 0.0), (0.5, 0.866025), (-0.5, 0.866025), (-1.0, 0.0), (-0.5, -0.866025),
                 (0.5, -0.866025)]


def test_the_hexagonal_rings_hold_six_e_points_nearest_first():
    points = search.envelope_points(R, H, _box(10, 10), strategy='hexagonal', max_points=18)
    assert _indices(points[:6]) == HEX_RING_1
    for p, (u, v) in zip(points, HEX_RING_1_XY):
        assert (p.x, p.y) == pytest.approx((R[0] + H * u, R[1] + H * v), abs=1e-6 * H)
        assert p.envelope == 1
    ring_2 = points[6:18]
    assert [p.envelope for p in ring_2] == [2] * 12
    # The six at sqrt(3) S (between two ring-1 points) come before the six corners at 2 S.
    distances = [math.hypot(p.x - R[0], p.y - R[1]) / H for p in ring_2]
    assert distances == pytest.approx([math.sqrt(3.0)] * 6 + [2.0] * 6)
    assert len(search.hex_ring(3)) == 18 and len(search.hex_ring(7)) == 42


@pytest.mark.parametrize('halves', [(3.5, 3.5), (2.5, 1.5), (7.3, 2.1), (1.2, 6.6)])
def test_hexagonal_points_are_inside_distinct_never_the_centre_and_all_of_them(halves):
    bounds = (2.0 * halves[0] * H, 2.0 * halves[1] * H)
    points = search.envelope_points(R, H, bounds, strategy='hexagonal')
    indices = _indices(points)
    assert len(indices) == len(set(indices)) and (0, 0) not in indices
    for p in points:
        assert abs(p.x - R[0]) < bounds[0] / 2.0 and abs(p.y - R[1]) < bounds[1] / 2.0
    # Every triangular lattice point strictly inside, found by brute force.
    expected = set()
    for q in range(-30, 31):
        for t in range(-30, 31):
            u, v = q + t / 2.0, t * math.sqrt(3.0) / 2.0
            if abs(u) < halves[0] - 1e-9 and abs(v) < halves[1] - 1e-9 and (q, t) != (0, 0):
                expected.add((q, t))
    assert set(indices) == expected


def test_the_triangular_lattice_leaves_no_hole_wider_than_s_over_sqrt3():
    # The centre and rings 1-2 of the triangular lattice (18 points at 3 mm) leave no position
    # of the disc of radius sqrt(3) S (5.2 mm) farther than S / sqrt(3) (1.73 mm) from a
    # descent; the square lattice's centre and envelopes 1-2 (24 points at 2.5 mm) leave
    # S / sqrt(2) (1.77 mm) over the disc of radius 2 S (5 mm).
    for strategy, spacing, count, reach, hole in (
            ('hexagonal', H, 18, math.sqrt(3.0) * H, H / math.sqrt(3.0)),
            ('envelope', S, 24, 2.0 * S, S / math.sqrt(2.0))):
        points = [(0.0, 0.0)] + [(p.x, p.y) for p in search.envelope_points(
            (0.0, 0.0), spacing, (0.1, 0.1), strategy=strategy, max_points=count)]
        worst = 0.0
        for i in range(-40, 41):
            for j in range(-40, 41):
                x, y = reach * i / 40.0, reach * j / 40.0
                if math.hypot(x, y) <= reach:
                    worst = max(worst, min(math.hypot(x - a, y - b) for a, b in points))
        assert 0.97 * hole <= worst <= hole + 1e-12, strategy     # the grid misses the corner


def test_a_tried_position_rules_out_the_hexagonal_point_within_half_a_spacing():
    state = search.SearchState(R, H, _box(10, 10), strategy='hexagonal')
    state.mark_tried((R[0] + 0.5 * H, R[1] + 0.2 * H))     # 0.54 S from (0, 0) and (1, 0)
    state.mark_tried((R[0] + 1.4 * H, R[1]))                # 0.4 S from (1, 0): yes
    # The corner between (0, 0), (1, 0) and (0, 1) is S / sqrt(3) from each: none.
    state.mark_tried((R[0] + 0.5 * H, R[1] + H / (2.0 * math.sqrt(3.0))))
    assert state.tried_e == {(1, 0)}
    first = state.next_point()
    assert (first.e_x, first.e_y) == (0, 1)            # ring 1's first untried point
