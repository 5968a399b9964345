"""A learned aim offset: where vials went in, less where vision said to aim (beyond the paper).

The paper's Conclusion: a search "biased towards an area ... offsetting any calibration
error". A hand-eye calibration's error is fixed for a cell (DESIGN.md 5: drawn once per
campaign), so the vector from a detected target to where a vial actually went in repeats from
trial to trial, and its mean is learned here, across trials, and added to the next aim.

Only the robot's own observations teach it: the detected target the trial's first descent
aimed from (the home image's target, the close-up's for the visual baseline) and the point of
the descent after which the workflow released the vial as placed (its own placed test, never
the simulation's truth). One estimate is kept per modality: the modalities aim from images
taken at different heights, and the tactile ones correct the vial's place in the grasp, so
their offsets differ.

The estimate is the mean of the samples shrunk towards zero by ``prior`` pseudo-samples (one:
the calibration's own claim that the offset is zero, so one trial's random part, the vial's
place in the grasp, does not move the aim by all of itself), and once ``window`` samples are
in it follows them as an exponentially weighted mean (a cell that drifts, a re-mounted camera).
A sample farther than ``max_sample`` from the aim is refused: larger than the search's reach,
it says more about the scene (another slot, a detection gone wrong) than the calibration.

That mean has a fixed point: a trial that goes in at its first descent brings the aim itself
as its sample, so once most trials go in first time the estimate stops moving, wherever in the
slot's capture it stands (seen in the cell: ``docs/results.md``). ``method='posterior'`` uses
what each trial says instead: the slot lay within the capture radius ``c`` of the point the
vial went in at and farther than ``c`` from every point where a descent of that trial met the
rim. Over a grid of offsets ``b`` it multiplies, per trial, the chance of that region under a
Gaussian of the trial's own random error (``residual_std``: the vial's place in the grasp, the
pixels) around ``b``, and a Gaussian prior of the calibration's error (``prior_std``); the
estimate is the posterior mean over the last ``window`` trials. ``c`` is the modality's
measured capture radius (1 mm for the tactile stop, 1.75 mm with the force method's lead-in:
``docs/benchmarks.md``), one value for every key of a learner.

The file is YAML, written whole on every update (a temporary file renamed over it), beside
the hand-eye calibration by default; a file that cannot be read is an error, never an offset
of zero in silence.
"""

import dataclasses
import math
import os
import pathlib
import tempfile

import numpy as np
import yaml

from vial_insertion.search import finite_pair

DEFAULT_FILE = '~/.ros/vial_insertion/aim_offset.yaml'
FILE_VERSION = 1
DEFAULT_WINDOW = 20
DEFAULT_PRIOR = 1.0
# [m] the search's reach: the paper's envelopes 1 and 2 at 2.5 mm go 5 mm out along each axis
DEFAULT_MAX_SAMPLE = 0.005
METHODS = ('mean', 'posterior')
# method 'posterior': the tactile stop's capture radius (docs/benchmarks.md, "Tactile stop:
# capture radius of a slot"), the random error left after the in-hand correction (the detected
# target's std over the reference scenes, 0.26-0.29 mm: docs/results.md), and the reference's
# hand-eye error budget per axis (1.1 mm translation, reference.yaml errors).
DEFAULT_CAPTURE_RADIUS = 0.001
DEFAULT_RESIDUAL_STD = 0.0003
DEFAULT_PRIOR_STD = 0.0015
GRID_STEP = 0.0001              # [m] of the posterior's grid


@dataclasses.dataclass(frozen=True)
class Estimate:
    """One modality's learned offset: ``x``, ``y`` (m, base_link), from ``samples`` trials."""

    x: float = 0.0
    y: float = 0.0
    samples: int = 0
    # method 'posterior': the last trials, each (placed, (missed, ...)), points less the aim
    trials: tuple = ()

    @property
    def xy(self):
        """Return the offset as an ``(x, y)`` tuple (m)."""
        return (self.x, self.y)


def _finite_pair(value, what):
    """Return the (x, y) of a point (a longer one's first two), or ValueError naming it."""
    try:
        items = tuple(value)[:2]
    except TypeError:
        raise ValueError(f'{what} must be a pair of numbers, got {value!r}') from None
    return finite_pair(items, what)


def _gaussian_blur(image, sigma_cells):
    """Return ``image`` blurred by a Gaussian of ``sigma_cells`` (zero outside), separably."""
    if sigma_cells <= 0.0:
        return image
    half = max(1, int(math.ceil(4.0 * sigma_cells)))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma_cells) ** 2)
    k /= k.sum()
    out = np.apply_along_axis(lambda row: np.convolve(row, k, mode='same'), 0, image)
    return np.apply_along_axis(lambda row: np.convolve(row, k, mode='same'), 1, out)


def posterior_offset(trials, capture_radius, residual_std, prior_std, extent):
    """Return the posterior mean ``(x, y)`` (m) of the offset from ``trials`` (see the module).

    ``trials``: each ``(placed, missed)``, the point the vial went in at (None for a search
    that ran out: the slot was nowhere it looked) and the points whose descents met the rim,
    each less the aim (m). ``extent``: the offsets considered lie within +-extent per axis.
    """
    reach = extent + capture_radius + 4.0 * residual_std
    n = int(math.ceil(reach / GRID_STEP))
    axis = np.arange(-n, n + 1) * GRID_STEP
    x, y = np.meshgrid(axis, axis, indexing='ij')
    log_post = -(x * x + y * y) / (2.0 * prior_std * prior_std)
    log_post[(np.abs(x) > extent) | (np.abs(y) > extent)] = -np.inf
    c2 = capture_radius * capture_radius
    for placed, missed in trials:
        region = np.ones_like(x, dtype=bool) if placed is None else \
            (x - placed[0]) ** 2 + (y - placed[1]) ** 2 < c2
        for m in missed:
            region &= (x - m[0]) ** 2 + (y - m[1]) ** 2 >= c2
        chance = _gaussian_blur(region.astype(float), residual_std / GRID_STEP)
        # A trial the model cannot explain (an empty region) is weighed as barely possible,
        # not as impossible: one odd trial must not empty the posterior.
        log_post = log_post + np.log(chance + 1e-9)
    weight = np.exp(log_post - np.max(log_post))
    total = weight.sum()
    return float((weight * x).sum() / total), float((weight * y).sum() / total)


class AimOffset:
    """The learned offsets of a cell, one per modality, persisted to ``path`` (or not: None)."""

    def __init__(self, path=None, window=DEFAULT_WINDOW, prior=DEFAULT_PRIOR,
                 max_sample=DEFAULT_MAX_SAMPLE, load=True, method='mean',
                 capture_radius=DEFAULT_CAPTURE_RADIUS, residual_std=DEFAULT_RESIDUAL_STD,
                 prior_std=DEFAULT_PRIOR_STD):
        """Load ``path`` when it exists (a missing file: nothing learned yet; ``load`` false:
        start from nothing whatever it holds, as a reset would).

        Raises:
            ValueError: a bad parameter, or a file that is not an aim offset file.

        """
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f'window must be an integer >= 1, got {window!r}')
        if not (isinstance(prior, (int, float)) and math.isfinite(prior) and prior >= 0.0):
            raise ValueError(f'prior must be a number >= 0, got {prior!r}')
        if not (isinstance(max_sample, (int, float)) and math.isfinite(max_sample)
                and max_sample > 0.0):
            raise ValueError(f'max_sample must be > 0 m, got {max_sample!r}')
        if method not in METHODS:
            raise ValueError(f'method must be one of {", ".join(METHODS)}, got {method!r}')
        for name, value, zero_ok in (('capture_radius', capture_radius, False),
                                     ('residual_std', residual_std, True),
                                     ('prior_std', prior_std, False)):
            if not (isinstance(value, (int, float)) and math.isfinite(value)
                    and (value > 0.0 or (zero_ok and value == 0.0))):
                raise ValueError(f'{name} must be a number {">= 0" if zero_ok else "> 0"} m, '
                                 f'got {value!r}')
        self.method = method
        self.capture_radius = float(capture_radius)
        self.residual_std = float(residual_std)
        self.prior_std = float(prior_std)
        self.window = window
        self.prior = float(prior)
        self.max_sample = float(max_sample)
        self.path = pathlib.Path(os.path.expanduser(str(path))) if path else None
        self._estimates = {}
        if load:
            self.load()

    def load(self):
        """Replace the estimates with the file's (none when it does not exist); ValueError."""
        self._estimates = {}
        if self.path is not None and self.path.exists():
            self._estimates = _read(self.path)

    def estimate(self, key):
        """Return the Estimate of ``key`` (a modality); zero from no samples when unknown."""
        return self._estimates.get(key, Estimate())

    def offset(self, key):
        """Return the ``(x, y)`` offset (m) to add to the aim of a ``key`` trial."""
        return self.estimate(key).xy

    def keys(self):
        """Return the keys with an estimate, sorted."""
        return sorted(self._estimates)

    def update(self, key, aimed, placed, missed=()):
        """Learn from one trial: aimed at ``aimed`` (the detection), placed at ``placed``.

        ``missed``: the points of the trial's descents that met the rim (method 'posterior').
        ``placed`` None: a search that ran out, all of its descents ``missed`` (method
        'posterior' only: the mean has no sample from it).

        Returns:
            (accepted, message): False with the reason for a sample refused; the file is
            written when one is accepted.

        Raises:
            ValueError: a key that is not a non-empty string, or points that are not finite.
            OSError: the file could not be written (the estimate in memory is updated).

        """
        if not isinstance(key, str) or not key:
            raise ValueError(f'the key must be a non-empty string, got {key!r}')
        ax, ay = _finite_pair(aimed, 'the aimed point')
        misses = tuple(_finite_pair(m, 'a missed point') for m in missed)
        misses = tuple((mx - ax, my - ay) for mx, my in misses)
        if placed is None:
            if self.method != 'posterior' or not misses:
                return False, (f'{key}: no sample: a search that ran out teaches only the '
                               'posterior, from its rim hits')
            return self._add(key, None, misses, f'{key}: {len(misses)} rim hits, no slot')
        px, py = _finite_pair(placed, 'the placed point')
        sx, sy = px - ax, py - ay
        distance = math.hypot(sx, sy)
        if distance > self.max_sample:
            return False, (f'{key}: sample ({1000 * sx:+.2f}, {1000 * sy:+.2f}) mm refused: '
                           f'{1000 * distance:.2f} mm from the aim, beyond '
                           f'{1000 * self.max_sample:.2f} mm')
        return self._add(key, (sx, sy), misses,
                         f'{key}: sample ({1000 * sx:+.2f}, {1000 * sy:+.2f}) mm')

    def _add(self, key, sample, misses, what):
        old = self.estimate(key)
        n = old.samples + 1
        if self.method == 'posterior':
            trials = (old.trials + ((sample, misses),))[-self.window:]
            x, y = posterior_offset(trials, self.capture_radius, self.residual_std,
                                    self.prior_std, self.max_sample)
            new = Estimate(x=x, y=y, samples=n, trials=trials)
        else:
            sx, sy = sample
            weight = 1.0 / min(n + self.prior, float(self.window))
            new = Estimate(x=old.x + weight * (sx - old.x), y=old.y + weight * (sy - old.y),
                           samples=n)
        self._estimates[key] = new
        self.save()
        return True, (f'{what}; offset now '
                      f'({1000 * new.x:+.2f}, {1000 * new.y:+.2f}) mm from {n} trial(s)')

    def reset(self):
        """Forget every estimate (and write the empty file)."""
        self._estimates = {}
        self.save()

    def save(self):
        """Write the estimates to ``path`` (nothing without one); OSError when it fails."""
        if self.path is None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        data = {'version': FILE_VERSION,
                'offsets': {k: _entry(e) for k, e in sorted(self._estimates.items())}}
        fd, tmp = tempfile.mkstemp(prefix='.aim_offset.', dir=str(self.path.parent))
        try:
            with os.fdopen(fd, 'w') as f:
                f.write('# The learned aim offset of this cell (vial_insertion.aim_offset): m in '
                        'base_link, added\n# to the detected target; reset with '
                        '/insertion/reset_aim_offset.\n')
                yaml.safe_dump(data, f, sort_keys=False)
            os.replace(tmp, self.path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def _entry(estimate):
    entry = {'x': estimate.x, 'y': estimate.y, 'samples': estimate.samples}
    if estimate.trials:
        entry['trials'] = [{'placed': None if placed is None else list(placed),
                            'missed': [list(m) for m in missed]}
                           for placed, missed in estimate.trials]
    return entry


def _trials_of(value, where):
    if not isinstance(value, list):
        raise ValueError(f'{where}: trials must be a list')
    trials = []
    for i, t in enumerate(value):
        if not isinstance(t, dict) or not isinstance(t.get('missed', []), list):
            raise ValueError(f'{where}: trials[{i}] is not a mapping of placed and missed')
        placed = None if t.get('placed') is None else \
            _finite_pair(t.get('placed'), f'{where}: trials[{i}] placed')
        missed = tuple(_finite_pair(m, f'{where}: trials[{i}] missed')
                       for m in t.get('missed', []))
        trials.append((placed, missed))
    return tuple(trials)


def _read(path):
    """Return the estimates of an aim offset file; ValueError naming the file and the fault."""
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f'aim offset file {path}: cannot be read: {e}') from None
    if not isinstance(data, dict) or data.get('version') != FILE_VERSION or \
            not isinstance(data.get('offsets'), dict):
        raise ValueError(f'aim offset file {path}: not a version {FILE_VERSION} aim offset '
                         "file (a mapping with 'version' and 'offsets')")
    out = {}
    for key, entry in data['offsets'].items():
        if not isinstance(entry, dict):
            raise ValueError(f'aim offset file {path}: {key!r} is not a mapping')
        try:
            x, y = _finite_pair((entry['x'], entry['y']), f'{key!r} x, y')
        except (KeyError, ValueError) as e:
            raise ValueError(f'aim offset file {path}: {key!r}: {e}') from None
        samples = entry.get('samples')
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ValueError(f'aim offset file {path}: {key!r} samples must be an integer '
                             f'>= 1, got {samples!r}')
        trials = _trials_of(entry['trials'], f'aim offset file {path}: {key!r}') \
            if 'trials' in entry else ()
        out[str(key)] = Estimate(x=x, y=y, samples=samples, trials=trials)
    return out


def learn(learner, outcome):
    """Learn from a finished trial (a workflow.TrialOutcome); return (accepted, message).

    The sample is the intended vial position of the descent the workflow released after, less
    the detected target the trial aimed from (``outcome.aim_reference``). A trial that did not
    release the vial as placed teaches the mean nothing; one whose search ran out tells the
    posterior where the slot is not (every descent met the rim).
    The truth of a simulation is never read: ``outcome.success`` is not looked at.
    """
    if not outcome.released:
        if outcome.failure_reason == 'search_exhausted' and outcome.aim_reference is not None:
            # Every descent met the rim: where the slot is not (the posterior only).
            return learner.update(outcome.modality, outcome.aim_reference, None,
                                  outcome.descent_points)
        return False, f'{outcome.modality}: no sample: the vial was not released as placed'
    if outcome.aim_reference is None or not outcome.descent_points:
        return False, f'{outcome.modality}: no sample: no detected target or no descent'
    # Every descent before the released one met the rim (the guarded loop searched on).
    return learner.update(outcome.modality, outcome.aim_reference, outcome.descent_points[-1],
                          outcome.descent_points[:-1])
