"""The stop-height search (vial_insertion.stop_height_search): its model, order and evidence."""

import math

import numpy as np
import pytest

from vial_insertion.search import SearchState
from vial_insertion.stop_height_search import StopHeightModel, StopHeightSearch

C, W = 0.001, 0.00075                   # the reference slot (its drawing's chamfer)
FLAT = 0.061                            # r_z + V_h of the DIGIT grasp
BOUNDS = (0.025, 0.025)                 # the neighbours' centres, 25 mm pitch
MODEL = StopHeightModel(capture_radius=C, lead_in=W)


def test_the_lead_in_model_stops_lower_the_nearer_the_slot():
    d = np.array([0.0, 0.001, 0.00125, 0.0015, 0.00175, 0.003])
    assert MODEL.depth(d) == pytest.approx([W, W, 0.0005, 0.00025, 0.0, 0.0])


@pytest.mark.parametrize('field, value', [
    ('capture_radius', 0.0), ('capture_radius', float('nan')), ('lead_in', -0.001),
    ('target_std', -1.0), ('rack_height_std', 0.0), ('height_noise', 0.0),
    ('capture_radius', 0.00015), ('outlier', 1.0), ('miss_floor', -0.1), ('capture_radius', 'one'),
    ('capture_radius', True), ('target_std', 0.1), ('rack_height_std', 1.0),
])
def test_a_bad_model_constant_is_refused_naming_it(field, value):
    with pytest.raises(ValueError, match=field):
        StopHeightModel(**{field: value})


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match='target_xy'):
        StopHeightSearch((float('nan'), 0.0), BOUNDS, FLAT)
    with pytest.raises(ValueError, match='bounds'):
        StopHeightSearch((0.0, 0.0), (-0.01, 0.01), FLAT)
    with pytest.raises(ValueError, match='flat_top_z'):
        StopHeightSearch((0.0, 0.0), BOUNDS, None)
    with pytest.raises(ValueError, match='max_points'):
        StopHeightSearch((0.0, 0.0), BOUNDS, FLAT, max_points=-1)
    search = StopHeightSearch((0.0, 0.0), BOUNDS, FLAT)
    with pytest.raises(ValueError, match='grip_z'):
        search.mark_stop((0.0, 0.0), float('inf'))


def test_without_heights_the_points_cover_the_prior_outwards_clear_of_the_failed_ones():
    # Only "not here": each failed point rules out the disc of radius c round it, and each
    # next point covers the most of the prior's mass left, so they spread out from the target
    # like a covering (each at least 3/4 c from the others: its disc mostly new ground),
    # every one inside the bounds.
    r = (0.4, -0.2)
    search = StopHeightSearch(r, BOUNDS, FLAT, MODEL)
    failed = [r]
    search.mark_tried(r)
    for _ in range(12):
        p = search.next_point()
        xy = (p.x, p.y)
        assert all(math.dist(xy, q) >= 0.75 * C for q in failed), (xy, failed)
        assert abs(xy[0] - r[0]) < BOUNDS[0] / 2 and abs(xy[1] - r[1]) < BOUNDS[1] / 2
        failed.append(xy)
        search.mark_tried(xy)
    # The first lies just outside the ruled-out disc, where the prior is densest.
    assert C < math.dist(failed[1], r) < 2.0 * C
    assert search.handed_out[0].envelope == 2 and not search.exhausted
    assert [s[1] for s in search.stops] == [None] * 13
    assert 0.0 < search.unexplored() < 0.5


def test_on_a_rack_unlike_the_model_the_heights_lose_their_weight():
    # Stop heights that no slot position explains under the lead-in model (each stop 2 mm
    # below the one before, deeper than any lead-in) leave the model little weight against
    # heights that say nothing; heights that fit it keep it.
    odd = StopHeightSearch((0.0, 0.0), BOUNDS, FLAT, MODEL)
    odd.mark_stop((0.0, 0.0), FLAT)
    odd.mark_stop((0.002, 0.0), FLAT - 0.002)
    odd.mark_stop((-0.002, 0.0), FLAT - 0.004)
    fits = StopHeightSearch((0.0, 0.0), BOUNDS, FLAT, MODEL)
    fits.mark_stop((0.0, 0.0), FLAT - 0.0005)
    fits.mark_stop((-0.003, 0.0), FLAT)
    assert odd.height_model_weight() < 0.2 < 0.8 < fits.height_model_weight()


def test_a_point_handed_out_is_not_handed_out_again_before_its_descent_is_reported():
    search = StopHeightSearch((0.0, 0.0), BOUNDS, FLAT, MODEL)
    search.mark_stop((0.0, 0.0), FLAT)
    first, second = search.next_point(), search.next_point()
    assert math.dist((first.x, first.y), (second.x, second.y)) >= C


def test_a_stop_on_the_lead_in_puts_the_next_point_on_its_ring():
    # Two stops: the target's, 0.5 mm lower than the second's on the flat top 3 mm away. The
    # lead-in model puts the slot 1.25 mm from the target (c + w - 0.5 mm); the next point
    # then covers that ring, on the side away from the flat stop, where a search of
    # heights alike goes elsewhere.
    r, flat_point = (0.0, 0.0), (-0.003, 0.0)
    low = StopHeightSearch(r, BOUNDS, FLAT, MODEL)
    low.mark_stop(r, FLAT + 0.0007 - 0.0005)
    low.mark_stop(flat_point, FLAT + 0.0007)
    same = StopHeightSearch(r, BOUNDS, FLAT, MODEL)
    same.mark_stop(r, FLAT + 0.0007)
    same.mark_stop(flat_point, FLAT + 0.0007)
    x, y, posterior = low.posterior()
    gx, gy = np.meshgrid(x, y)
    ring = np.abs(np.hypot(gx, gy) - 0.00125) < 0.0002
    assert posterior[ring].sum() > 0.8            # the slot is on the ring ...
    _, _, flat_posterior = same.posterior()
    assert flat_posterior[ring].sum() < 0.5       # ... which heights alike do not say
    p = low.next_point()
    assert math.hypot(p.x, p.y) < 0.00125 + C and p.x > 0.0
    q = same.next_point()
    assert (p.x, p.y) != (q.x, q.y)


def test_the_search_reads_its_misses_with_a_smaller_capture_then_is_exhausted():
    # Bounds of 2 mm: the target's failed disc covers most of the box at c = 1 mm. A slot
    # that takes less than the model says may lie between the failed points, so the box is
    # searched again at c / 2 and c / 4 (each point's level), then the search is exhausted:
    # 49 points in all (known answer), none at a failed one.
    search = StopHeightSearch((0.0, 0.0), (0.002, 0.002), FLAT, MODEL)
    search.mark_tried((0.0, 0.0))
    points, failed = [], [(0.0, 0.0)]
    while (p := search.next_point()) is not None:
        assert min(math.dist((p.x, p.y), q) for q in failed) >= search.capture_radius / 2
        points.append(p)
        failed.append((p.x, p.y))
        search.mark_tried((p.x, p.y))
        assert len(points) < 100
    assert search.exhausted and search.next_point() is None
    assert len(points) == 49 and search.capture_radius == pytest.approx(C / 4)
    assert [p.level for p in points] == sorted(p.level for p in points)
    assert {p.level for p in points} == {0, 1, 2}
    capped = StopHeightSearch((0.0, 0.0), BOUNDS, FLAT, MODEL, max_points=2)
    capped.mark_tried((0.0, 0.0))
    assert capped.next_point() and capped.next_point() and capped.next_point() is None


def _descents(search, slot, rack_z, rng, limit=25):
    """Descents until one within c of ``slot``: the first at the target, the rest searched."""
    point, n = search.target, 1
    while math.dist(point, slot) >= C:
        if n == limit:
            return None
        grip_z = rack_z - float(MODEL.depth(math.dist(point, slot))) + rng.normal(0.0, 5e-5)
        search.mark_stop(point, grip_z)
        nxt = search.next_point()
        if nxt is None:
            return None
        point, n = (nxt.x, nxt.y), n + 1
    return n


def test_on_the_lead_in_model_it_needs_fewer_descents_than_the_lattices():
    # 30 slots drawn about the target with 1.2 mm per axis (the reference's aim error before
    # anything is learned), racks 1 mm high or low, stop heights 0.05 mm noisy; the same
    # scenes for each search. Known answer of these seeds: every slot found by all three (10
    # at the first descent); the stop-height search takes 2.60 descents a trial (at most 6)
    # against 3.83 (11) for the hexagonal lattice at sqrt(3) c and 3.80 (18) for the square
    # one at 1.25 mm (the DIGIT modalities' default).
    rng = np.random.default_rng(7)
    scenes = [(tuple(rng.normal(0.0, 0.0012, 2)), FLAT + rng.normal(0.0, 0.001))
              for _ in range(30)]
    searches = {
        'stop_height': lambda: StopHeightSearch((0.0, 0.0), BOUNDS, FLAT, MODEL),
        'hexagonal': lambda: SearchState((0.0, 0.0), math.sqrt(3.0) * C, BOUNDS,
                                         strategy='hexagonal'),
        'envelope': lambda: SearchState((0.0, 0.0), 0.00125, BOUNDS),
    }
    counts = {}
    for name, make in searches.items():
        noise = np.random.default_rng(11)
        counts[name] = [_descents(make(), slot, rack_z, noise) for slot, rack_z in scenes]
    assert all(None not in c for c in counts.values()), counts
    means = {name: float(np.mean(c)) for name, c in counts.items()}
    assert means['stop_height'] == pytest.approx(2.60, abs=0.01), means
    assert means['stop_height'] < means['hexagonal'] - 0.5, means
    assert means['stop_height'] < means['envelope'] - 0.5, means
    assert max(counts['stop_height']) < max(counts['hexagonal']), counts
