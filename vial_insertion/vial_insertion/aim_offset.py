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

The file is YAML, written whole on every update (a temporary file renamed over it), beside
the hand-eye calibration by default; a file that cannot be read is an error, never an offset
of zero in silence.
"""

import dataclasses
import math
import os
import pathlib
import tempfile

import yaml

DEFAULT_FILE = '~/.ros/vial_insertion/aim_offset.yaml'
FILE_VERSION = 1
DEFAULT_WINDOW = 20
DEFAULT_PRIOR = 1.0
# [m] the search's reach: the paper's envelopes 1 and 2 at 2.5 mm go 5 mm out along each axis
DEFAULT_MAX_SAMPLE = 0.005


@dataclasses.dataclass(frozen=True)
class Estimate:
    """One modality's learned offset: ``x``, ``y`` (m, base_link), from ``samples`` trials."""

    x: float = 0.0
    y: float = 0.0
    samples: int = 0

    @property
    def xy(self):
        """Return the offset as an ``(x, y)`` tuple (m)."""
        return (self.x, self.y)


def _finite_pair(value, what):
    try:
        x, y = (float(v) for v in value[:2])
    except (TypeError, ValueError, IndexError):
        raise ValueError(f'{what} must be two numbers, got {value!r}') from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f'{what} must be finite, got {value!r}')
    return x, y


class AimOffset:
    """The learned offsets of a cell, one per modality, persisted to ``path`` (or not: None)."""

    def __init__(self, path=None, window=DEFAULT_WINDOW, prior=DEFAULT_PRIOR,
                 max_sample=DEFAULT_MAX_SAMPLE, load=True):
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

    def update(self, key, aimed, placed):
        """Learn from one trial: aimed at ``aimed`` (the detection), placed at ``placed``.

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
        px, py = _finite_pair(placed, 'the placed point')
        sx, sy = px - ax, py - ay
        distance = math.hypot(sx, sy)
        if distance > self.max_sample:
            return False, (f'{key}: sample ({1000 * sx:+.2f}, {1000 * sy:+.2f}) mm refused: '
                           f'{1000 * distance:.2f} mm from the aim, beyond '
                           f'{1000 * self.max_sample:.2f} mm')
        old = self.estimate(key)
        n = old.samples + 1
        weight = 1.0 / min(n + self.prior, float(self.window))
        new = Estimate(x=old.x + weight * (sx - old.x), y=old.y + weight * (sy - old.y),
                       samples=n)
        self._estimates[key] = new
        self.save()
        return True, (f'{key}: sample ({1000 * sx:+.2f}, {1000 * sy:+.2f}) mm; offset now '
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
                'offsets': {k: {'x': e.x, 'y': e.y, 'samples': e.samples}
                            for k, e in sorted(self._estimates.items())}}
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
        out[str(key)] = Estimate(x=x, y=y, samples=samples)
    return out


def learn(learner, outcome):
    """Learn from a finished trial (a workflow.TrialOutcome); return (accepted, message).

    The sample is the intended vial position of the descent the workflow released after, less
    the detected target the trial aimed from (``outcome.aim_reference``). A trial that did not
    release the vial as placed teaches nothing: where it failed says where the slot is not.
    The truth of a simulation is never read: ``outcome.success`` is not looked at.
    """
    if not outcome.released:
        return False, f'{outcome.modality}: no sample: the vial was not released as placed'
    if outcome.aim_reference is None or not outcome.descent_points:
        return False, f'{outcome.modality}: no sample: no detected target or no descent'
    return learner.update(outcome.modality, outcome.aim_reference, outcome.descent_points[-1])
