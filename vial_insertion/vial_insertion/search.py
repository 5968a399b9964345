"""Bounded search for the targeted slot after a descent stopped on the rack's rim.

The paper (Method, "Search Algorithm"): trial points ``t = r + S * e`` with ``e`` integer on
the edge of the square envelope ``[-E, E]^2`` (``max(|e_x|, |e_y|) == E``), ``E = 1, 2, ...``,
skipping the points already tried (the set ``V``), kept inside the bounds
``r_x +- r_w / 2``, ``r_y +- r_h / 2`` fitted to the neighbouring slots, until an envelope lies
wholly beyond those bounds. ``S`` is 2.5 mm in the paper.

What the paper leaves open is decided here, once, for every strategy:

- Bounds are exclusive: a point exactly on ``r_x +- r_w / 2`` (within ``ON_BOUND_TOL * S``) is
  dropped. The bounds come from the neighbouring slots' centres, so a point on the bound is a
  neighbour's centre: a descent there would put the vial into the wrong slot, the very thing
  the paper's bounds exist to prevent.
- Order within a ring: nearest to ``r`` first (squared Euclidean distance in ``e``), ties
  broken by angle counter-clockwise from ``+x`` (seen from above, REP-103 ``z`` up), so the
  first point of every ring is ``(+E, 0)``. The paper gives no order. The placement error is
  near-isotropic Gaussian, so of one ring's points the edge midpoints are the likeliest to
  hold the slot and the corners (``sqrt(2)`` farther) the least; the extra travel between
  non-adjacent ring points is millimetres, negligible next to the lift and descent that every
  attempt costs anyway.
- ``V`` is matched on the lattice: a tried integer ``e`` rules out that point; a tried
  position rules out the lattice point whose open ``S x S`` cell contains it (per axis
  ``|p - t| < S / 2``), so one real descent, wherever it landed, rules out at most one point,
  and a position exactly half-way between two (measure zero in practice) rules out neither:
  a wrongly skipped point is never searched again, a repeated one only costs one attempt.
- The centre ``r`` itself (``e = (0, 0)``) is never a trial point: it is the first descent,
  made before any search.

Strategies are functions of the lattice extent registered by name in ``STRATEGIES``, so a new
search order is a new function and not a new branch in this module. ``'envelope'`` is the
paper's; ``'coarse_to_fine'`` is BEYOND THE PAPER (its Discussion proposes it, untested).

``'hexagonal'`` (BEYOND THE PAPER) lays its points on a triangular lattice of spacing ``S``
instead: ``r + S * (q + s / 2, s * sqrt(3) / 2)`` for integer axial indices ``(q, s)``, kept in
``SearchPoint.e_x``, ``e_y``, in rings of hexagonal distance ``E = 1, 2, ...`` (6 E points each;
within a ring nearest first, ties counter-clockwise from ``+x``, as the square rings). A slot
takes a descent within its capture radius ``c`` of its centre; a square lattice leaves no
point farther than ``S / sqrt(2)`` from anywhere, a triangular one no point farther than
``S / sqrt(3)``: covering the plane without holes needs ``S <= sqrt(2) c`` on the square
lattice, ``S <= sqrt(3) c`` on the triangular one, which at those limits has a point per
``3 c^2 sqrt(3) / 2 = 2.6 c^2`` against the square's ``2 c^2``: 0.77 times as many descents
for the same area. The bounds, ``V`` and the centre are as
for the square lattice; a tried position rules out the lattice point within ``S / 2`` of it
(the disc inscribed in its hexagonal cell).

Pure Python: no rclpy, no numpy.
"""

import dataclasses
import math
import operator

# The paper's search spacing S (m).
PAPER_SPACING = 0.0025

# A point whose offset from r is within this fraction of S of a bound counts as on the bound
# (and is excluded); a tried position this close to half-way between two points matches
# neither. Far above the rounding of r + S * e for workspace-sized r (about 1e-16 m)
# and far below any real spacing, so it only decides the float ties that hand-typed bounds
# like 3 * 2.5 mm produce.
ON_BOUND_TOL = 1e-9

# Refuse to enumerate more lattice points than this without a max_points limit: a spacing
# typed in mm where m was meant (or bounds in mm) would otherwise hang the planner.
MAX_LATTICE_POINTS = 1_000_000

STRATEGIES = {}
# The lattice of each strategy: 'square' (r + S * e) or 'hexagonal' (the triangular lattice).
GEOMETRIES = {}
SQRT3_2 = math.sqrt(3.0) / 2.0


@dataclasses.dataclass(frozen=True)
class SearchPoint:
    """One trial position ``(x, y) = r + S * (e_x, e_y)``.

    Attributes:
        x, y: trial position (m), in the frame of the target.
        e_x, e_y: integer lattice index, in units of the spacing ``S`` for every strategy.
        envelope: ``max(|e_x|, |e_y|)``, the paper's ``E`` of the ring holding the point.
        level: spacing level (0 for ``'envelope'``; for ``'coarse_to_fine'`` the lattice of
            level ``k`` has spacing ``S * 2 ** (L - k)``, ``L`` the last level).

    """

    x: float
    y: float
    e_x: int
    e_y: int
    envelope: int
    level: int = 0


def register_strategy(name, geometry='square'):
    """Return a decorator that registers a strategy function under ``name``.

    A square strategy is called as ``strategy(nx, ny)`` with the largest lattice indices inside
    the bounds (``|e_x| <= nx``, ``|e_y| <= ny``; both at least 0) and yields
    ``(e_x, e_y, level)`` in trial order. The caller converts indices to positions, drops the
    tried points and applies ``max_points``; a strategy must yield only indices inside that
    box, never ``(0, 0)``, and never one index twice. A hexagonal strategy is called as
    ``strategy(hx, hy)`` with the bounds' half-extents in units of ``S`` and yields axial
    ``(q, s, level)``; the caller drops those outside the bounds.
    """
    if geometry not in ('square', 'hexagonal'):
        raise ValueError(f"geometry must be 'square' or 'hexagonal', got {geometry!r}")

    def decorator(func):
        if name in STRATEGIES:
            raise ValueError(f'search strategy {name!r} is already registered')
        STRATEGIES[name] = func
        GEOMETRIES[name] = geometry
        return func
    return decorator


def _ring_order_key(index):
    """Return the key of the documented ring order: nearest, then counter-clockwise."""
    e_x, e_y = index
    return (e_x * e_x + e_y * e_y, math.atan2(e_y, e_x) % (2.0 * math.pi))


def ring(envelope, nx, ny):
    """Return the indices with ``max(|e_x|, |e_y|) == envelope`` inside the box, in ring order.

    Only the part of the ring inside ``|e_x| <= nx``, ``|e_y| <= ny`` is built (cost linear in
    the ring, not in the box), ordered nearest first, ties counter-clockwise from ``+x``.
    """
    points = []
    if envelope <= nx:
        for e_y in range(-min(envelope, ny), min(envelope, ny) + 1):
            points.append((envelope, e_y))
            points.append((-envelope, e_y))
    if envelope <= ny:
        # The columns e_x = +-envelope were taken above: only |e_x| < envelope here.
        m = min(envelope - 1, nx)
        for e_x in range(-m, m + 1):
            points.append((e_x, envelope))
            points.append((e_x, -envelope))
    points.sort(key=_ring_order_key)
    return points


@register_strategy('envelope')
def envelope_strategy(nx, ny):
    """Yield the paper's search: the edge of envelope E = 1, 2, ... until one lies outside.

    Envelope ``E`` has a point inside the bounds exactly when ``E <= nx`` or ``E <= ny``
    (``(E, 0)`` or ``(0, E)``), and so does every smaller envelope: the first envelope
    wholly outside is ``max(nx, ny) + 1`` and the search stops there.
    """
    for envelope in range(1, max(nx, ny) + 1):
        for e_x, e_y in ring(envelope, nx, ny):
            yield e_x, e_y, 0


@register_strategy('coarse_to_fine')
def coarse_to_fine_strategy(nx, ny):
    """Yield an outside-in, halving-spacing search. BEYOND THE PAPER.

    The paper's Discussion proposes exploring "from the maximum bounds inward, dynamically
    modifying the search spacing similar to a binary search", so that a too-large ``S`` can no
    longer step over the slot. A failed descent gives no direction, so the "binary search"
    here is over resolution: level 0 uses the coarsest power-of-two multiple of ``S`` that still
    has a point inside the bounds, ``S * 2 ** L`` with ``2 ** L <= max(nx, ny)``; each next
    level halves the spacing and adds only the points that the coarser levels lacked, down to
    ``S`` itself. Within a level the rings (in that level's units) run from the outermost
    inward, each ring in the documented ring order. Every lattice point inside the bounds is
    visited once, the same set as ``'envelope'``, in a different order.
    """
    widest = max(nx, ny)
    if widest < 1:
        return
    last_level = widest.bit_length() - 1
    for level in range(last_level + 1):
        step = 2 ** (last_level - level)
        coarser = 2 * step
        mx, my = nx // step, ny // step
        for envelope in range(max(mx, my), 0, -1):
            for a_x, a_y in ring(envelope, mx, my):
                e_x, e_y = a_x * step, a_y * step
                if level > 0 and e_x % coarser == 0 and e_y % coarser == 0:
                    continue  # visited on a coarser level
                yield e_x, e_y, level


def hex_offset(q, s):
    """Return the offset from ``r`` of axial index ``(q, s)``, in units of ``S``."""
    return (q + 0.5 * s, SQRT3_2 * s)


def hex_distance(q, s):
    """Return the hexagonal ring of axial index ``(q, s)`` (its lattice steps from ``r``)."""
    return (abs(q) + abs(s) + abs(q + s)) // 2


def hex_ring(envelope):
    """Return the axial indices of hexagonal ring ``envelope`` (6 E of them), in ring order."""
    points = [(q, s) for q in range(-envelope, envelope + 1)
              for s in range(-envelope, envelope + 1) if hex_distance(q, s) == envelope]
    # Squared distance q^2 + q s + s^2 (in S^2) is an integer: exact ties, broken by angle.
    points.sort(key=lambda qs: (qs[0] * qs[0] + qs[0] * qs[1] + qs[1] * qs[1],
                                math.atan2(*reversed(hex_offset(*qs))) % (2.0 * math.pi)))
    return points


@register_strategy('hexagonal', geometry='hexagonal')
def hexagonal_strategy(hx, hy):
    """Yield the rings of the triangular lattice outwards, each nearest first. BEYOND THE PAPER.

    Ring ``E``'s points lie at least ``E * sqrt(3) / 2`` from ``r`` and every point inside the
    bounds lies within ``sqrt(hx^2 + hy^2)`` of it: past that ring none can be inside.
    """
    reach = math.hypot(hx, hy)
    envelope = 1
    while envelope * SQRT3_2 < reach:
        for q, s in hex_ring(envelope):
            yield q, s, 0
        envelope += 1


def finite_pair(value, name):
    """Return ``value`` as a tuple of two finite floats, or raise ValueError."""
    try:
        items = tuple(value)
    except TypeError:
        raise ValueError(f'{name} must be a pair of numbers, got {value!r}') from None
    if len(items) != 2:
        raise ValueError(f'{name} must hold exactly 2 numbers, got {len(items)}')
    try:
        pair = (float(items[0]), float(items[1]))
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be numeric, got {value!r}') from None
    if not all(math.isfinite(v) for v in pair):
        raise ValueError(f'{name} must be finite (no NaN or inf), got {pair}')
    return pair


def _index_pair(value, name):
    """Return ``value`` as a tuple of two ints, or raise ValueError (floats are refused)."""
    try:
        items = tuple(value)
        if len(items) != 2 or any(isinstance(v, bool) for v in items):
            raise TypeError
        return (operator.index(items[0]), operator.index(items[1]))
    except TypeError:
        raise ValueError(f'{name} must be a pair of integers, got {value!r}') from None


def _largest_index_inside(half_extent, spacing):
    """Return the largest n with ``n * spacing`` strictly inside ``half_extent``; -1 if none."""
    q = half_extent / spacing
    if not math.isfinite(q):
        raise ValueError(
            f'spacing {spacing!r} is too small for the bounds (half-extent {half_extent!r})')
    return math.ceil(q - ON_BOUND_TOL) - 1


class _Lattice:
    """The validated lattice ``r + S * e`` inside the bounds, shared by the public API."""

    def __init__(self, target_xy, spacing, bounds_wh, strategy, max_points):
        self.r_x, self.r_y = finite_pair(target_xy, 'target_xy')
        try:
            spacing = float(spacing)
        except (TypeError, ValueError):
            raise ValueError(f'spacing must be a number, got {spacing!r}') from None
        if not math.isfinite(spacing) or spacing <= 0.0:
            raise ValueError(f'spacing must be finite and > 0 (m), got {spacing!r}')
        self.spacing = spacing
        width, height = finite_pair(bounds_wh, 'bounds_wh')
        if width < 0.0 or height < 0.0:
            raise ValueError(f'bounds_wh must be >= 0 (m), got {(width, height)}')
        if not isinstance(strategy, str) or strategy not in STRATEGIES:
            raise ValueError(
                f'unknown search strategy {strategy!r}; known: {sorted(STRATEGIES)}')
        self.strategy = strategy
        if isinstance(max_points, bool):
            raise ValueError(f'max_points must be an integer >= 0, got {max_points!r}')
        try:
            max_points = operator.index(max_points)
        except TypeError:
            raise ValueError(
                f'max_points must be an integer >= 0, got {max_points!r}') from None
        if max_points < 0:
            raise ValueError(f'max_points must be >= 0 (0: no limit), got {max_points}')
        self.max_points = max_points
        self.geometry = GEOMETRIES[strategy]
        self.nx = _largest_index_inside(width / 2.0, spacing)
        self.ny = _largest_index_inside(height / 2.0, spacing)
        if self.nx < 0 or self.ny < 0:
            # A zero-width bound holds no point at all under the exclusive rule.
            self.nx = self.ny = -1
        # Half-extents in units of S, less the tolerance that makes the bounds exclusive.
        self.hx = width / 2.0 / spacing - ON_BOUND_TOL
        self.hy = height / 2.0 / spacing - ON_BOUND_TOL
        if self.geometry == 'hexagonal':
            if not (math.isfinite(self.hx) and math.isfinite(self.hy)):
                raise ValueError(f'spacing {spacing!r} is too small for the bounds '
                                 f'{(width, height)}')
            # The triangular lattice has 2 / sqrt(3) points per S^2: estimated before counting.
            count = int(4.0 * max(self.hx, 0.0) * max(self.hy, 0.0) / SQRT3_2)
            if count <= MAX_LATTICE_POINTS:
                count = self.size()
        else:
            count = self.size()
        if max_points == 0 and count > MAX_LATTICE_POINTS:
            raise ValueError(
                f'{count} search points fit the bounds {(width, height)} at spacing '
                f'{spacing}: more than {MAX_LATTICE_POINTS}; check the units (m) or pass '
                'max_points')

    def size(self):
        """Return how many lattice points lie inside the bounds, the centre excluded."""
        if self.geometry == 'hexagonal':
            return sum(1 for _ in self.points())
        if self.nx < 0:
            return 0
        return (2 * self.nx + 1) * (2 * self.ny + 1) - 1

    def _inside(self, u, v):
        return abs(u) < self.hx and abs(v) < self.hy

    def index_of(self, xy):
        """Return the index whose open ``S x S`` cell holds position ``xy``, or None.

        On the triangular lattice: the index within ``S / 2`` of ``xy``, or None.
        """
        p_x, p_y = xy
        if self.geometry == 'hexagonal':
            u, v = (p_x - self.r_x) / self.spacing, (p_y - self.r_y) / self.spacing
            s_f = v / SQRT3_2
            q_f = u - 0.5 * s_f
            # The nearest lattice point is one of the four around the fractional index.
            best = None
            for q in (math.floor(q_f), math.floor(q_f) + 1):
                for s_i in (math.floor(s_f), math.floor(s_f) + 1):
                    du, dv = hex_offset(q, s_i)
                    d = math.hypot(u - du, v - dv)
                    if best is None or d < best[0]:
                        best = (d, (int(q), int(s_i)))
            return best[1] if best[0] < 0.5 - ON_BOUND_TOL else None
        index = []
        for p, r in ((p_x, self.r_x), (p_y, self.r_y)):
            k = round((p - r) / self.spacing)
            # Half-way (within the float slack of ON_BOUND_TOL): documented to match neither.
            if not abs(p - (r + self.spacing * k)) < self.spacing * (0.5 - ON_BOUND_TOL):
                return None
            index.append(int(k))
        return tuple(index)

    def tried_indices(self, tried, tried_e):
        """Return the set of lattice indices that ``tried`` positions and ``tried_e`` name."""
        indices = set()
        for i, item in enumerate(tried):
            xy = (item.x, item.y) if isinstance(item, SearchPoint) else item
            index = self.index_of(finite_pair(xy, f'tried[{i}]'))
            if index is not None:
                indices.add(index)
        for i, item in enumerate(tried_e):
            indices.add(_index_pair(item, f'tried_e[{i}]'))
        return indices

    def points(self):
        """Yield every SearchPoint of the strategy in order (nothing filtered)."""
        if self.geometry == 'hexagonal':
            if self.hx <= 0.0 or self.hy <= 0.0:
                return
            for q, s, level in STRATEGIES[self.strategy](self.hx, self.hy):
                u, v = hex_offset(q, s)
                if self._inside(u, v):
                    yield SearchPoint(x=self.r_x + self.spacing * u,
                                      y=self.r_y + self.spacing * v, e_x=q, e_y=s,
                                      envelope=hex_distance(q, s), level=level)
            return
        if self.nx < 0:
            return
        for e_x, e_y, level in STRATEGIES[self.strategy](self.nx, self.ny):
            yield SearchPoint(
                x=self.r_x + self.spacing * e_x, y=self.r_y + self.spacing * e_y,
                e_x=e_x, e_y=e_y, envelope=max(abs(e_x), abs(e_y)), level=level)


def envelope_points(target_xy, spacing, bounds_wh, tried=(), max_points=0,
                    strategy='envelope', *, tried_e=()):
    """Return the trial points of a bounded search around ``target_xy``, in trial order.

    Args:
        target_xy: the target ``(r_x, r_y)`` (m).
        spacing: the lattice spacing ``S`` (m), > 0; the finest spacing for
            ``'coarse_to_fine'``. The paper uses ``PAPER_SPACING`` (2.5 mm).
        bounds_wh: ``(r_w, r_h)`` (m), >= 0: the search box spans ``r_x +- r_w / 2``,
            ``r_y +- r_h / 2``, exclusive (see the module docstring).
        tried: positions ``(x, y)`` (m) or SearchPoints already tried (the paper's ``V``),
            each ruling out the lattice point whose ``S x S`` cell holds it.
        max_points: return at most this many points (0: all).
        strategy: a name in ``STRATEGIES``: ``'envelope'`` (the paper's),
            ``'coarse_to_fine'`` or ``'hexagonal'`` (beyond the paper).
        tried_e: integer indices ``(e_x, e_y)`` already tried, matched exactly (axial
            ``(q, s)`` for ``'hexagonal'``).

    Returns:
        A list of SearchPoint, no duplicates, never the centre, all inside the bounds.

    Raises:
        ValueError: on a non-finite target, ``spacing <= 0``, negative bounds, an unknown
            strategy, a bad ``max_points`` or tried entry, or a lattice too fine to
            enumerate without ``max_points``.

    """
    lattice = _Lattice(target_xy, spacing, bounds_wh, strategy, max_points)
    skip = lattice.tried_indices(tried, tried_e)
    return list(_untried(lattice.points(), skip, lattice.max_points))


class SearchState:
    """The search of one target: tracks the tried set and hands out the next point.

    ``next_point()`` records the point it returns as tried (the caller is about to descend
    there); ``mark_tried()`` adds positions tried otherwise (say, where the descent actually
    stopped). Both feed one set of lattice indices, so the order of the calls does not matter.
    """

    def __init__(self, target_xy, spacing, bounds_wh, strategy='envelope', max_points=0,
                 tried=(), tried_e=()):
        """Validate like ``envelope_points`` (same arguments) and start before the first point.

        ``max_points`` (0: no limit) caps how many points ``next_point`` hands out.
        """
        self._lattice = _Lattice(target_xy, spacing, bounds_wh, strategy, max_points)
        self._tried = self._lattice.tried_indices(tried, tried_e)
        self._order = self._lattice.points()
        self._handed_out = []
        self._exhausted = False

    @property
    def target(self):
        """Return the target ``(r_x, r_y)`` (m)."""
        return (self._lattice.r_x, self._lattice.r_y)

    @property
    def strategy(self):
        """Return the strategy name."""
        return self._lattice.strategy

    @property
    def handed_out(self):
        """Return the points handed out so far, in order."""
        return tuple(self._handed_out)

    @property
    def tried_e(self):
        """Return the lattice indices known to be tried."""
        return frozenset(self._tried)

    @property
    def exhausted(self):
        """Return True once ``next_point`` has returned None."""
        return self._exhausted

    def mark_tried(self, xy):
        """Record a tried position ``(x, y)`` (m) or SearchPoint; it is never handed out."""
        self._tried |= self._lattice.tried_indices((xy,), ())

    def mark_stop(self, xy, grip_z):
        """Record a failed descent at ``xy`` that stopped at TCP height ``grip_z``.

        A lattice order reads only where it was (``mark_tried``); the height is for the
        searches that read it (``stop_height_search``).
        """
        self.mark_tried(xy)

    def mark_tried_e(self, e):
        """Record a tried lattice index ``(e_x, e_y)``."""
        self._tried |= self._lattice.tried_indices((), (e,))

    def next_point(self):
        """Return the next untried SearchPoint and record it as tried; None when done."""
        if self._exhausted:
            return None
        if self._lattice.max_points and len(self._handed_out) >= self._lattice.max_points:
            self._exhausted = True
            return None
        # The order is fixed and the tried set only grows, so a point passed over here is
        # never needed later: one pass over the strategy's order serves the whole search.
        for point in self._order:
            index = (point.e_x, point.e_y)
            if index in self._tried:
                continue
            self._tried.add(index)
            self._handed_out.append(point)
            return point
        self._exhausted = True
        return None

    def remaining(self):
        """Return the points still to come, in order, without consuming them."""
        if self._exhausted:
            return []
        limit = 0
        if self._lattice.max_points:
            limit = self._lattice.max_points - len(self._handed_out)
        return list(_untried(self._lattice.points(), self._tried, limit))


def _untried(points, skip, limit):
    """Yield the points whose index is not in ``skip``, at most ``limit`` of them (0: all)."""
    count = 0
    for point in points:
        if (point.e_x, point.e_y) in skip:
            continue
        yield point
        count += 1
        if count == limit:
            return
