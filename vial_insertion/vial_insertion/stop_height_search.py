"""A search that reads where each failed descent stopped: BEYOND THE PAPER (issue 13, item 2).

The lattice searches of ``search`` use only *where* a descent failed: its point is crossed
off and the next one comes from a fixed order. A stop says more. A vial whose axis is within
the slot's capture radius ``c`` of its centre goes in; one a little farther lands on the
lead-in (the chamfer round the hole) and is stopped lower than on the flat rack top, the
lower the nearer it was: with a 45-degree lead-in ``w`` wide, ``depth(d) = clip(c + w - d, 0,
w)`` below the flat top at a distance ``d`` from the centre. Measured in the DIGIT cell at the
slow approach's 3 mm/s (``bench/tactile_capture.py --speed 3``, which prints where each
descent came to rest): vials 1.13, 1.25, 1.39, 1.50, 1.64, 1.75 and 2.0 mm off the reference
slot's centre came to rest 0.69, 0.57, 0.44, 0.33, 0.20, 0.09 and 0.02 mm below the rack top,
which ``c`` = 1 mm and ``w`` = 0.8 mm give within 0.04 mm (the drawing's chamfer is 0.75 mm;
the vial's bottom edge adds the rest); 1 mm off went in. The flat top's own height is not
known to better than the rack's height tolerance (``rack_height_std``), so one stop alone says
little; two stops, one of them on the flat top, put the slot on a ring round the other, and
each further stop narrows it.

The search keeps that as a posterior over the slot's centre ``s`` (a grid of ``grid_step``
over the search box, or ``target_std`` a few times round the target where that is smaller)
and the flat top's stop height ``h`` (a grid of ``h_step`` over ``+- 3.5 rack_height_std``
round the nominal one):

- prior: ``s ~ N(target, target_std^2 I)``, ``h ~ N(flat_top_z, rack_height_std^2)``;
- each stop at ``p`` with the TCP at ``z``: the chance that a descent ``d = |p - s|`` off did
  not go in, ``1 - (1 - miss_floor) * sigmoid((c - d) / grid_step)``, times the chance of its
  height, ``(1 - outlier) * N(z; h - depth(d), height_noise^2) + outlier / (7 rack_height_std)``:
  a stop that fits no height of the model (the vial tilted, a rim of another shape) counts
  only as "not here", and a descent within ``c`` that stopped all the same still leaves the
  slot possible there;
- a rack unlike the model (another lead-in, a tighter hole) gives heights that fit no slot
  position: beside the lead-in model the search keeps a null model in which heights say
  nothing (each uniform over the height grid), prior weight ``NULL_PRIOR``, and averages the
  two by their evidence, so heights that the model cannot explain lose their say
  (``height_model_weight``);
- the next point is the grid point with the most posterior probability within ``c`` of it
  (the posterior over ``s`` convolved with the disc of radius ``c``), inside the search box
  and never within ``c / 2`` of a failed point;
- once less than ``REFINE_BELOW`` of the prior's mass in the box lies farther than ``c`` from
  every failed point, the likely part of the box is searched at that ``c``: a slot that takes
  less than the model says (a rack tighter than its constants) may lie between the failed
  points, so the search goes on with ``c`` halved (the height model kept), down to ``c / 4``;
  it is exhausted once less than ``min_probability`` of that mass is open at ``c / 4`` (the
  lattices' "left its bounds"), or when ``max_points`` were handed out.

It reads only the robot's own observations: the points it descended at and the TCP height at
which each stopped. The model's constants are the cell's: ``c`` and ``w`` from the capture
bench for the stop in use (``docs/benchmarks.md``), the height tolerance from the rack's
drawing (the reference scenario's error model, DESIGN.md 5). A wrong ``c`` or ``w`` makes the
rings wrong: the null model and the halved ``c`` soften that, but do not undo it. On the
lead-in model (``bench/search_model.py``, 30 seeded slots): the tight rack (``c`` 0.5 mm,
``w`` 0.55 mm) with its own constants 30 of 30 found in 4.53 descents, the hexagonal lattice
at ``sqrt(3) c`` 28 of 30 in 8.07; with the reference's constants 15 of 30, as the 1.25 mm
lattice tuned to the reference (16 of 30).

numpy only; no rclpy.
"""

import dataclasses
import math

import numpy as np

from vial_insertion.search import SearchPoint, finite_pair

NAME = 'stop_height'
# [m] the grid of the slot's centre: far finer than the capture radius, coarse enough that
# a search box of 20 x 20 mm is 40 000 cells
DEFAULT_GRID_STEP = 0.0001
# [m] the grid of the flat top's stop height
DEFAULT_H_STEP = 0.00005
H_SPAN = 3.5                    # the height grid's half-width in rack_height_std
TARGET_SPAN = 4.0               # the centre grid's half-width in target_std (plus c + w)
DEFAULT_MISS_FLOOR = 0.02       # a descent within c may still stop (the capture is not sharp)
DEFAULT_OUTLIER = 0.05          # a stop's height may fit no model height
DEFAULT_MIN_PROBABILITY = 0.001
MAX_SCALE = 0.005               # [m] the largest capture radius, aim or rack-height error
REFINEMENTS = 2                 # halvings of the capture radius before the search gives up
# the prior chance that the stop heights say nothing of the slot (a rack unlike the model)
NULL_PRIOR = 0.2
REFINE_BELOW = 0.05             # halve it once less of the prior's mass than this is open


@dataclasses.dataclass(frozen=True)
class StopHeightModel:
    """The constants of the stop-height search (module docstring), in metres."""

    capture_radius: float = 0.001
    lead_in: float = 0.0008
    target_std: float = 0.001
    rack_height_std: float = 0.001
    height_noise: float = 0.0001
    grid_step: float = DEFAULT_GRID_STEP
    h_step: float = DEFAULT_H_STEP
    miss_floor: float = DEFAULT_MISS_FLOOR
    outlier: float = DEFAULT_OUTLIER
    min_probability: float = DEFAULT_MIN_PROBABILITY

    def __post_init__(self):
        """Refuse a constant that is not a finite number in its range (ValueError)."""
        for name in ('capture_radius', 'target_std', 'rack_height_std', 'height_noise',
                     'grid_step', 'h_step'):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and
                                               math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a positive number (m), got {value!r}')
        # The grids grow with these (a centimetre of either is a grid of hundreds of
        # megabytes): an error that large is no search within a rack's pitch anyway.
        for name in ('capture_radius', 'target_std', 'rack_height_std'):
            if getattr(self, name) > MAX_SCALE:
                raise ValueError(f'{name} must be at most {MAX_SCALE} m, got '
                                 f'{getattr(self, name)!r}')
        if not (isinstance(self.lead_in, (int, float)) and math.isfinite(self.lead_in)
                and self.lead_in >= 0.0):
            raise ValueError(f'lead_in must be a number >= 0 (m), got {self.lead_in!r}')
        for name in ('miss_floor', 'outlier', 'min_probability'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value < 1.0):
                raise ValueError(f'{name} must lie in [0, 1), got {value!r}')
        if self.grid_step > self.capture_radius / 2.0:
            raise ValueError(f'capture_radius ({self.capture_radius}) must be at least twice '
                             f'the grid step ({self.grid_step})')

    def depth(self, d):
        """Return how far below the flat top a vial ``d`` off the centre stops (m)."""
        return np.clip(self.capture_radius + self.lead_in - d, 0.0, self.lead_in)


class StopHeightSearch:
    """The search of one target from the stops' heights; the interface of ``SearchState``.

    ``mark_stop(xy, grip_z)`` adds a failed descent's evidence; ``mark_tried(xy)`` one whose
    height says nothing (only "not here"). ``next_point()`` hands out the best point and
    records it as handed out; its evidence comes with the ``mark_stop`` after its descent.
    """

    def __init__(self, target_xy, bounds_wh, flat_top_z, model=StopHeightModel(),
                 max_points=0):
        """Set up the grids round ``target_xy`` (m) inside the box ``r +- bounds_wh / 2``.

        ``flat_top_z`` is the TCP height (m) at which a stop on the nominal rack's flat top
        comes to rest: ``r_z + V_h``. ``max_points`` (0: no limit) caps ``next_point``.
        """
        self._r = finite_pair(target_xy, 'target_xy')
        bw, bh = finite_pair(bounds_wh, 'bounds_wh')
        if bw < 0.0 or bh < 0.0:
            raise ValueError(f'bounds must be >= 0, got {(bw, bh)}')
        if not (isinstance(flat_top_z, (int, float)) and math.isfinite(flat_top_z)):
            raise ValueError(f'flat_top_z must be a finite number, got {flat_top_z!r}')
        if not isinstance(max_points, int) or isinstance(max_points, bool) or max_points < 0:
            raise ValueError(f'max_points must be an integer >= 0, got {max_points!r}')
        self.model = m = model
        self._max_points = max_points
        reach = TARGET_SPAN * m.target_std + m.capture_radius + m.lead_in
        # Exclusive bounds, as the lattices': a point on them is a neighbour's centre.
        half = (min(bw / 2.0 - m.grid_step / 2.0, reach),
                min(bh / 2.0 - m.grid_step / 2.0, reach))
        nx, ny = (max(0, int(math.floor(v / m.grid_step))) for v in half)
        self._ix = np.arange(-nx, nx + 1)
        self._iy = np.arange(-ny, ny + 1)
        self._x = self._r[0] + m.grid_step * self._ix
        self._y = self._r[1] + m.grid_step * self._iy
        gx, gy = np.meshgrid(self._x, self._y)          # (ny, nx): rows are y
        self._gx, self._gy = gx, gy
        nh = int(math.ceil(H_SPAN * m.rack_height_std / m.h_step))
        self._h = float(flat_top_z) + m.h_step * np.arange(-nh, nh + 1)
        log_prior_h = -0.5 * ((self._h - flat_top_z) / m.rack_height_std) ** 2
        # normalised over the grid: the models' evidences below are compared as they are
        self._log_prior_h = log_prior_h - np.log(np.exp(log_prior_h).sum())
        self._heights = 0                                # stops with a height
        d2 = (gx - self._r[0]) ** 2 + (gy - self._r[1]) ** 2
        self._log_prior_s = -0.5 * d2 / m.target_std ** 2
        # The capture radius the misses are read with: the model's, halved when the box is
        # searched at it (REFINEMENTS times at most).
        self._capture = m.capture_radius
        self._refinements = 0
        self._log_miss = np.zeros_like(d2)               # sum of log P(stopped | s)
        self._open = np.ones(d2.shape, dtype=bool)       # farther than c from every failure
        self._near = np.zeros(d2.shape, dtype=bool)      # within c / 2 of a failure
        # sum of log P(z | s, h); float32: exp and log over it are several times faster, and
        # its terms (a few units each, one per stop) lose nothing that matters
        self._log_height = np.zeros((self._h.size,) + d2.shape, dtype=np.float32)
        self._h32 = self._h.astype(np.float32)
        self._kernel = self._capture_kernel()
        self._handed_out = []
        self._stops = []
        self._pending = []
        self._exhausted = False

    # the SearchState interface ----------------------------------------------------------

    @property
    def target(self):
        """Return the target ``(r_x, r_y)`` (m)."""
        return self._r

    @property
    def strategy(self):
        """Return the strategy's name."""
        return NAME

    @property
    def handed_out(self):
        """Return the points handed out so far, in order."""
        return tuple(self._handed_out)

    @property
    def stops(self):
        """Return the evidence so far: ``((x, y), grip_z or None)`` per failed descent."""
        return tuple(self._stops)

    @property
    def exhausted(self):
        """Return True once ``next_point`` has returned None."""
        return self._exhausted

    def mark_tried(self, xy):
        """Record a failed descent at ``xy`` (m) whose stop height is not known."""
        self.mark_stop(xy, None)

    def mark_stop(self, xy, grip_z):
        """Record a failed descent at ``xy`` (m) that stopped with the TCP at ``grip_z`` (m).

        ``grip_z`` None: only "not here" (no height evidence).
        """
        p = finite_pair(xy, 'xy')
        if grip_z is not None and not (isinstance(grip_z, (int, float)) and
                                       math.isfinite(grip_z)):
            raise ValueError(f'grip_z must be a finite number or None, got {grip_z!r}')
        m = self.model
        d = np.hypot(self._gx - p[0], self._gy - p[1])
        self._add_miss(d)
        if grip_z is not None:
            # z - (h - depth), in units of the noise
            u = (np.float32(grip_z) - self._h32)[:, None, None] + \
                m.depth(d).astype(np.float32)[None, :, :]
            u *= np.float32(1.0 / m.height_noise)
            gauss = np.exp(np.float32(-0.5) * u * u)
            gauss *= np.float32((1.0 - m.outlier) / (math.sqrt(2.0 * math.pi) * m.height_noise))
            gauss += np.float32(m.outlier / (2.0 * H_SPAN * m.rack_height_std))
            self._log_height += np.log(gauss)
            self._heights += 1
        self._stops.append((p, None if grip_z is None else float(grip_z)))
        self._pending = [q for q in self._pending
                         if math.hypot(q[0] - p[0], q[1] - p[1]) >= m.grid_step]

    def next_point(self):
        """Return the best next SearchPoint (module docstring); None when there is none."""
        if self._exhausted:
            return None
        if self._max_points and len(self._handed_out) >= self._max_points:
            self._exhausted = True
            return None
        while self._refinements < REFINEMENTS and self.unexplored() < REFINE_BELOW:
            self._refine()
        if self.unexplored() < self.model.min_probability:
            self._exhausted = True
            return None
        q = self.capture_probability()
        # Never again at a failed point: a descent within c / 2 of one would mostly repeat it
        # (the disc round a failed point holds the posterior's leftovers, which the soft edge
        # of the capture can make the largest sum). Nor at a point handed out whose descent is
        # not reported yet.
        q = np.where(self._near, 0.0, q)
        for x, y in self._pending:
            q = np.where(np.hypot(self._gx - x, self._gy - y) < self._capture, 0.0, q)
        best = int(np.argmax(q))
        row, col = np.unravel_index(best, q.shape)
        x, y = float(self._x[col]), float(self._y[row])
        distance = math.hypot(x - self._r[0], y - self._r[1])
        point = SearchPoint(x=x, y=y, e_x=int(self._ix[col]), e_y=int(self._iy[row]),
                            envelope=int(math.ceil(distance / self.model.capture_radius
                                                   - 1e-9)), level=self._refinements)
        self._handed_out.append(point)
        self._pending.append((x, y))
        return point

    def remaining(self):
        """Return ``[]``: the points to come depend on the evidence still to come."""
        return []

    # the posterior ----------------------------------------------------------------------

    def posterior(self):
        """Return ``(x, y, P)``: the grid's axes (m) and the slot centre's posterior on it."""
        m = self.model
        log_h = self._log_height + self._log_prior_h.astype(np.float32)[:, None, None]
        top = log_h.max(axis=0)
        log_h -= top[None, :, :]
        base = self._log_prior_s - _log_sum(self._log_prior_s) + self._log_miss
        # The lead-in model's joint, and the null model's: heights that say nothing (each
        # uniform over the height grid's span), as when the rack is not the model's.
        with_heights = base + top + np.log(np.exp(log_h).sum(axis=0, dtype=np.float64))
        without = base + self._heights * math.log(1.0 / (2.0 * H_SPAN * m.rack_height_std))
        # Bayesian model averaging: each model weighted by its prior and its evidence.
        terms = (math.log(1.0 - NULL_PRIOR) + with_heights, math.log(NULL_PRIOR) + without)
        top_s = max(t.max() for t in terms)
        p = sum(np.exp(t - top_s) for t in terms)
        return self._x, self._y, p / p.sum()

    def height_model_weight(self):
        """Return the posterior weight of the lead-in model against heights saying nothing."""
        m = self.model
        log_h = self._log_height + self._log_prior_h.astype(np.float32)[:, None, None]
        top = log_h.max(axis=0)
        base = self._log_prior_s - _log_sum(self._log_prior_s) + self._log_miss
        with_heights = _log_sum(base + top + np.log(
            np.exp(log_h - top[None, :, :]).sum(axis=0, dtype=np.float64)))
        without = _log_sum(base) + self._heights * math.log(
            1.0 / (2.0 * H_SPAN * m.rack_height_std))
        a, b = math.log(1.0 - NULL_PRIOR) + with_heights, math.log(NULL_PRIOR) + without
        return 1.0 / (1.0 + math.exp(min(700.0, b - a)))

    def unexplored(self):
        """Return the share of the prior's mass in the box farther than ``c`` from every
        failed point."""
        prior = np.exp(self._log_prior_s)
        return float(prior[self._open].sum() / prior.sum())

    def capture_probability(self):
        """Return, per grid point, the posterior chance that a descent there goes in."""
        import cv2  # the disc convolution; cv2 is the perception stack's, already installed

        _, _, p = self.posterior()
        # filter2D correlates; the kernel is symmetric. Zero outside the grid: the box's
        # edges are where the neighbours' centres lie.
        return cv2.filter2D(p.astype(np.float64), -1, self._kernel,
                            borderType=cv2.BORDER_CONSTANT)

    @property
    def capture_radius(self):
        """Return the capture radius the misses are read with now (m)."""
        return self._capture

    def _p_in(self, d):
        """Return the model's chance that a descent ``d`` off the centre goes in."""
        m = self.model
        z = np.clip((self._capture - d) / m.grid_step, -50.0, 50.0)
        return (1.0 - m.miss_floor) / (1.0 + np.exp(-z))

    def _capture_kernel(self):
        radius = int(math.ceil(self._capture / self.model.grid_step)) + 1
        k = np.arange(-radius, radius + 1) * self.model.grid_step
        kx, ky = np.meshgrid(k, k)
        return self._p_in(np.hypot(kx, ky))

    def _add_miss(self, d):
        self._log_miss += np.log(np.maximum(1.0 - self._p_in(d), 1e-300))
        self._open &= d >= self._capture
        self._near |= d < self._capture / 2.0

    def _refine(self):
        """Read every miss again with the capture radius halved (module docstring)."""
        self._capture /= 2.0
        self._refinements += 1
        self._log_miss[:] = 0.0
        self._open[:] = True
        self._near[:] = False
        for p, _ in self._stops:
            self._add_miss(np.hypot(self._gx - p[0], self._gy - p[1]))
        self._kernel = self._capture_kernel()


def _log_sum(a):
    """Return ``log(sum(exp(a)))`` without overflow."""
    top = float(np.max(a))
    return top + math.log(float(np.exp(a - top).sum()))
