"""The paper's force stop condition as a pure, time-stamped state machine.

The paper (Method, "Force and Visual Feedback"): with the arm at rest, fill a FIFO with one
second of the arm's force estimate; its mean is the static value (the pose- and
payload-dependent offset). During the descent "the FIFO buffer is monitored against the
recorded static value, a deviation of more than 20% causes the robot to stop". What is
compared is the deviation of the one-second MEAN, so a step force needs about
``ratio * |static| / step`` of a buffer length before it trips: that delay is why the paper
saw large forces before a stop, and why it notes that longer buffers press harder.

Use: ``reset()`` when the arm comes to rest, ``add_sample()`` for every wrench message,
``zero()`` once the FIFO spans ``buffer_seconds``, ``arm()``, descend; every ``add_sample()``
and periodic ``check_silence()`` may return a ForceEvent, upon which the caller stops the
arm. An event disarms the monitor (it fires once); the next guarded move starts again with
``reset()``.

Decisions documented here:

- Deviation is the norm of the vector difference ``|q - static|``, not the difference of the
  norms: a lateral push on the vial turns the force vector without changing its length much.
- ``compare='fifo_mean'`` (default, the paper) compares the FIFO mean; ``compare='sample'``
  (BEYOND THE PAPER) compares each raw sample, reacting at once to a step but exposed to the
  full sample noise, so the trade-off can be measured on the same traces.
- ``compare='cusum'`` (BEYOND THE PAPER, issue 13's gentle contact) runs Page's cumulative
  sum test (E. S. Page, "Continuous inspection schemes", Biometrika 41, 1954) on each axis of
  the deviation, both signs, in units of that axis's noise: ``S = max(0, S + z - drift)`` for
  ``z = +-(f_i - static_i) / sigma_i``, a contact when any of the six sums exceeds ``limit``.
  ``sigma_i`` is the standard deviation ``zero()`` measured in the FIFO at rest, but never
  below ``cusum_sigma_floor`` (default the CB3's 3.6 N): one second of samples estimates it
  only to about 6 %, and the false-alarm rate is steep in it (a tenth too low takes the run
  length below from 155 to about 6 hours), so the rule scales by the larger of the two. Per
  axis and both signs because the sign convention of a controller's force estimate and the
  direction a rim pushes the vial need not be known. With the defaults (drift 0.5, limit 18)
  Siegmund's approximation of the run length (D. Siegmund, "Sequential Analysis", 1985,
  ARL = (exp(-2 d b) + 2 d b - 1) / (2 d^2), d the mean increment, b = limit + 1.166) gives
  about 7e7 samples between false alarms on white noise (155 hours armed at 125 Hz, six sums)
  and a 10 N step seen at 3.6 N of noise in about 8 samples (66 ms), against 0.26 s for the
  one-second FIFO mean on a 13 N static value. It is an absolute rule: ``arm()`` does not
  need ``min_static_norm`` for it. Its reach is in units of the noise, so a noisier sensor
  makes it silently blunter (at 30 N of noise it would let a vial be pushed far harder than
  the paper's rule): ``arm()`` REFUSES while the noise measured at rest exceeds
  ``cusum_sigma_max`` on any axis (default 10 N, the CB3's force precision), as it refuses a
  static value too small for the ratio rule.
- A static value whose norm is below ``min_static_norm`` makes the relative rule meaningless
  (its threshold sinks into the noise): ``arm()`` REFUSES with the reason, rather than
  flooring the threshold, so no guarded move runs on a silently altered stop rule.
- The FIFO is a time window ``(t_newest - buffer_seconds, t_newest]``: at 125 Hz it holds 125
  samples. It spans the buffer once samples have arrived for ``buffer_seconds`` since
  ``reset()``; ``zero()`` also refuses a window with a gap longer than ``silence_timeout``.
- A NaN or inf value, or a timestamp that goes backwards, is an 'invalid' event at once
  (armed or not) and the sample is not stored: a poisoned mean would hide a contact.

Pure Python: no rclpy, no numpy (a 125 Hz loop over 3-vectors is faster without it).
"""

import collections
import dataclasses
import math

COMPARE_MODES = ('fifo_mean', 'sample', 'cusum')

# The six sums of the 'cusum' rule, named for the log: axis and sign of the deviation.
_CUSUM_NAMES = ('+x', '+y', '+z', '-x', '-y', '-z')

# Slack (fraction of buffer_seconds) for float ties of sample times: t = i / 125 minus 1.0
# need not equal (i - 125) / 125 to the last bit, and the window must not flicker between
# 125 and 126 samples with it.
_TIME_TOL = 1e-9

# Recompute the running sums from the FIFO after this many updates, so float round-off in
# add-and-subtract cannot build up over a long armed descent.
_RESUM_EVERY = 1024


# The end of a refusal that more time at rest cures (the FIFO not yet full, or holding a gap
# of samples lost while disarmed): a caller may wait at rest and ask again.
WAIT_AT_REST = 'keep the arm at rest and wait'


class RefusedError(RuntimeError):
    """``zero()`` or ``arm()`` refused; ``reason`` says why, for the log and the caller."""

    def __init__(self, reason):
        """Keep ``reason`` as an attribute as well as the message."""
        super().__init__(reason)
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class ForceEvent:
    """Why the monitor asks the arm to stop.

    Attributes:
        reason: 'contact', 'invalid' or 'silent'.
        time: the sample's or the check's time (s).
        static: the static value (N), None when not zeroed.
        mean: the compared quantity (N): the FIFO mean ('fifo_mean') or the sample ('sample');
            for 'invalid' the offending sample as received.
        ratio: ``|mean - static| / |static|``; NaN where it cannot be computed.
        peak: peak ``|sample - static|`` (N) since ``arm()``; 0 when never armed.
        detail: a one-line human-readable explanation.

    """

    reason: str
    time: float
    static: tuple
    mean: tuple
    ratio: float
    peak: float
    detail: str = ''


@dataclasses.dataclass(frozen=True)
class StaticEstimate:
    """What ``zero()`` measured: the static value and how noisy the FIFO was around it."""

    value: tuple
    norm: float
    std: tuple
    samples: int
    span: float


def _norm(v):
    """Return the Euclidean norm of a 3-vector."""
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _positive(value, name, allow_zero=False):
    """Return ``value`` as a finite float > 0 (>= 0 with ``allow_zero``), or raise."""
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {value!r}') from None
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        bound = '>= 0' if allow_zero else '> 0'
        raise ValueError(f'{name} must be finite and {bound}, got {value!r}')
    return value


class ForceMonitorLogic:
    """One-second-FIFO force monitor with the paper's 20 % rule (see the module docstring)."""

    def __init__(self, buffer_seconds=1.0, ratio=0.2, silence_timeout=0.1,
                 min_static_norm=5.0, compare='fifo_mean', cusum_drift=0.5, cusum_limit=18.0,
                 cusum_sigma_floor=3.6, cusum_sigma_max=10.0):
        """Validate the parameters and start reset.

        Args:
            buffer_seconds: FIFO length (s); the paper uses one second.
            ratio: relative deviation that is a contact; the paper uses 0.2.
            silence_timeout: longest gap (s) between samples before the sensor counts as
                silent. 0.1 s is 12 missed samples at the CB3's 125 Hz, about 2 mm of
                unsupervised travel at a 20 mm/s guarded descent.
            min_static_norm: smallest ``|static|`` (N) that ``arm()`` accepts. 5 N puts the
                20 % threshold at 1 N or more; below that it sits within a few standard
                deviations of a one-second mean of the CB3 estimate (3.6 N per axis) and
                every descent would stop on noise. DESIGN: the static reading is "several
                newtons".
            compare: 'fifo_mean' (the paper), 'sample' or 'cusum' (beyond the paper).
            cusum_drift: the 'cusum' rule's allowance per sample, in noise standard
                deviations: half the smallest step (in sigma) it is tuned to find fastest.
            cusum_limit: the 'cusum' rule's decision limit, in noise standard deviations.
            cusum_sigma_floor: the least per-axis noise (N) the 'cusum' rule scales by; the
                CB3's 3.6 N (UR forum, as the simulated cell's ``wrench.noise_std``).
            cusum_sigma_max: the most per-axis noise (N) at rest with which the 'cusum' rule
                arms; the CB3's force precision, 10 N (same source, ``wrench.precision``).

        Raises:
            ValueError: on a non-finite or out-of-range parameter or an unknown ``compare``.

        """
        self.buffer_seconds = _positive(buffer_seconds, 'buffer_seconds')
        self.ratio = _positive(ratio, 'ratio')
        self.silence_timeout = _positive(silence_timeout, 'silence_timeout')
        self.min_static_norm = _positive(min_static_norm, 'min_static_norm', allow_zero=True)
        if compare not in COMPARE_MODES:
            raise ValueError(f'compare must be one of {COMPARE_MODES}, got {compare!r}')
        self.compare = compare
        self.cusum_drift = _positive(cusum_drift, 'cusum_drift', allow_zero=True)
        self.cusum_limit = _positive(cusum_limit, 'cusum_limit')
        self.cusum_sigma_floor = _positive(cusum_sigma_floor, 'cusum_sigma_floor')
        self.cusum_sigma_max = _positive(cusum_sigma_max, 'cusum_sigma_max')
        if self.cusum_sigma_max < self.cusum_sigma_floor:
            raise ValueError(f'cusum_sigma_max ({self.cusum_sigma_max}) must not be below '
                             f'cusum_sigma_floor ({self.cusum_sigma_floor})')
        self._fifo = collections.deque()
        self._last_t = None
        self.reset()

    # State -----------------------------------------------------------------------------

    def reset(self):
        """Disarm, forget the static value and empty the FIFO (call when the arm is at rest)."""
        self._fifo.clear()
        self._sum = [0.0, 0.0, 0.0]
        self._updates = 0
        self._fill_start = None
        self._static = None
        self._static_norm = None
        self._sigma = None
        self._cusum = [0.0] * 6
        self._armed = False
        self._peak = 0.0
        # The last time is kept: time must not go backwards across a reset either.

    @property
    def armed(self):
        """Return True while a guarded move is being monitored."""
        return self._armed

    @property
    def static(self):
        """Return the static value (N) from the last ``zero()``, or None."""
        return self._static

    @property
    def peak(self):
        """Return the peak ``|sample - static|`` (N) since ``arm()``."""
        return self._peak

    @property
    def last_sample_time(self):
        """Return the time of the newest stored sample, or None."""
        return self._last_t

    @property
    def fifo_len(self):
        """Return how many samples the FIFO holds."""
        return len(self._fifo)

    @property
    def fifo_span(self):
        """Return how long (s) samples have been collected since ``reset()``."""
        if self._fill_start is None:
            return 0.0
        return self._last_t - self._fill_start

    @property
    def fifo_full(self):
        """Return True once the FIFO spans ``buffer_seconds``."""
        return self.fifo_span >= self.buffer_seconds * (1.0 - _TIME_TOL)

    def fifo_mean(self):
        """Return the FIFO mean (N), or None when it is empty."""
        n = len(self._fifo)
        if n == 0:
            return None
        return (self._sum[0] / n, self._sum[1] / n, self._sum[2] / n)

    # Zeroing and arming ----------------------------------------------------------------

    def zero(self):
        """Take the FIFO mean as the static value and return the StaticEstimate.

        Raises:
            RefusedError: while armed (re-zeroing would hide a contact), before the FIFO
                spans ``buffer_seconds``, or when it holds a gap longer than
                ``silence_timeout`` (that is not one second of data).

        """
        if self._armed:
            raise RefusedError('cannot zero while armed: disarm or reset first')
        if not self.fifo_full:
            raise RefusedError(
                f'FIFO spans {self.fifo_span:.3f} s of the {self.buffer_seconds:.3f} s '
                f'needed to zero: {WAIT_AT_REST}')
        gap = self._largest_gap()
        if gap > self.silence_timeout:
            raise RefusedError(
                f'FIFO has a {gap:.3f} s gap between samples (silence timeout '
                f'{self.silence_timeout:.3f} s): {WAIT_AT_REST}')
        self._resum()
        mean = self.fifo_mean()
        n = len(self._fifo)
        std = tuple(
            math.sqrt(sum((s[1 + i] - mean[i]) ** 2 for s in self._fifo) / n) for i in range(3))
        self._static = mean
        self._static_norm = _norm(mean)
        self._sigma = tuple(max(v, self.cusum_sigma_floor) for v in std)
        return StaticEstimate(
            value=mean, norm=self._static_norm, std=std, samples=n,
            span=self._fifo[-1][0] - self._fifo[0][0])

    def arm(self):
        """Start monitoring a guarded move against the static value.

        Raises:
            RefusedError: when not zeroed, or ``|static|`` is below ``min_static_norm``.

        """
        if self._static is None:
            raise RefusedError('cannot arm: not zeroed (call zero() at rest first)')
        if self.compare == 'cusum' and max(self._sigma) > self.cusum_sigma_max:
            raise RefusedError(
                'cannot arm: the force noise at rest is ' +
                ', '.join(f'{v:.2f}' for v in self._sigma) + ' N per axis, above '
                f'cusum_sigma_max {self.cusum_sigma_max:.2f} N, where the CUSUM rule would '
                'only stop on a far larger force')
        if self.compare != 'cusum' and (
                self._static_norm < self.min_static_norm or self._static_norm == 0.0):
            raise RefusedError(
                f'cannot arm: |static| = {self._static_norm:.3f} N is below min_static_norm '
                f'{self.min_static_norm:.3f} N, where a {self.ratio:.0%} rule is meaningless')
        self._armed = True
        self._peak = 0.0
        self._cusum = [0.0] * 6

    @property
    def sigma(self):
        """Return the per-axis noise (N) the 'cusum' rule scales by, None before ``zero()``."""
        return self._sigma

    @property
    def cusum(self):
        """Return the six sums of the 'cusum' rule (+x, +y, +z, -x, -y, -z), in sigma."""
        return tuple(self._cusum)

    def stop_rule(self):
        """Return the stop rule in force once zeroed, in words, for logs and answers."""
        if self.compare == 'cusum':
            sigma = ('sigma not yet measured' if self._sigma is None else
                     'sigma ' + ', '.join(f'{v:.2f}' for v in self._sigma) + ' N')
            return (f'CUSUM of each axis of the deviation beyond {self.cusum_limit:g} sigma '
                    f'(drift {self.cusum_drift:g} sigma; {sigma})')
        if self._static_norm is None:
            return f'{self.compare} beyond {self.ratio:.0%} of |static|'
        return (f'{self.ratio * self._static_norm:.2f} N of deviation of the {self.compare} '
                f'({self.ratio:.0%} of |static|)')

    def disarm(self):
        """Stop monitoring (the guarded move ended without an event)."""
        self._armed = False

    # Samples ---------------------------------------------------------------------------

    def add_sample(self, t, force_xyz):
        """Store one wrench sample and, while armed, check it; return a ForceEvent or None.

        Args:
            t: the sample's time stamp (s), non-decreasing.
            force_xyz: the force (N), three numbers.

        Raises:
            ValueError: when ``force_xyz`` is not three numbers (a programming error, unlike a
                NaN from the sensor, which is an 'invalid' event).

        """
        try:
            values = tuple(force_xyz)
        except TypeError:
            raise ValueError(f'force_xyz must be 3 numbers, got {force_xyz!r}') from None
        if len(values) != 3:
            raise ValueError(f'force_xyz must hold 3 numbers, got {len(values)}')
        try:
            f = (float(values[0]), float(values[1]), float(values[2]))
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f'sample must be numeric, got t={t!r}, {force_xyz!r}') from None
        if not (math.isfinite(t) and all(math.isfinite(v) for v in f)):
            return self._event('invalid', t, f, math.nan, f'non-finite sample t={t}, f={f}')
        if self._last_t is not None and t < self._last_t:
            return self._event(
                'invalid', t, f, math.nan,
                f'sample time {t} is before the previous one {self._last_t}')
        self._push(t, f)
        if not self._armed:
            return None
        deviation = _norm((f[0] - self._static[0], f[1] - self._static[1],
                           f[2] - self._static[2]))
        self._peak = max(self._peak, deviation)
        if self.compare == 'cusum':
            return self._cusum_check(t, f)
        compared = self.fifo_mean() if self.compare == 'fifo_mean' else f
        ratio = self._ratio(compared)
        if ratio > self.ratio:
            return self._event(
                'contact', t, compared, ratio,
                f'{self.compare} deviates {ratio:.1%} of |static| = {self._static_norm:.2f} N '
                f'(limit {self.ratio:.0%})')
        return None

    def check_silence(self, t_now):
        """Return a 'silent' ForceEvent when armed and no sample came for ``silence_timeout``.

        Raises:
            ValueError: on a non-finite ``t_now``.

        """
        t_now = float(t_now)
        if not math.isfinite(t_now):
            raise ValueError(f't_now must be finite, got {t_now!r}')
        if not self._armed:
            return None
        silent_for = t_now - self._last_t
        if silent_for > self.silence_timeout:
            mean = self.fifo_mean()
            return self._event(
                'silent', t_now, mean, self._ratio(mean),
                f'no wrench sample for {silent_for:.3f} s (timeout '
                f'{self.silence_timeout:.3f} s)')
        return None

    # Internals -------------------------------------------------------------------------

    def _cusum_check(self, t, f):
        """Update the six sums with sample ``f``; a 'contact' event when one passes the limit."""
        sums, static, sigma, drift = self._cusum, self._static, self._sigma, self.cusum_drift
        for i in range(3):
            z = (f[i] - static[i]) / sigma[i]
            sums[i] = max(0.0, sums[i] + z - drift)
            sums[3 + i] = max(0.0, sums[3 + i] - z - drift)
        worst = max(range(6), key=sums.__getitem__)
        if sums[worst] <= self.cusum_limit:
            return None
        return self._event(
            'contact', t, f, self._ratio(f),
            f'CUSUM {_CUSUM_NAMES[worst]} reached {sums[worst]:.1f} sigma (limit '
            f'{self.cusum_limit:g}, sigma {sigma[worst % 3]:.2f} N); sample '
            f'{_norm(tuple(a - b for a, b in zip(f, static))):.2f} N from static')

    def _push(self, t, f):
        """Append a valid sample and drop the ones older than the window."""
        fifo = self._fifo
        if self._fill_start is None:
            self._fill_start = t
        fifo.append((t, f[0], f[1], f[2]))
        self._sum[0] += f[0]
        self._sum[1] += f[1]
        self._sum[2] += f[2]
        # Window (t - buffer, t]; the slack evicts a sample lying on the edge consistently.
        horizon = t - self.buffer_seconds * (1.0 - _TIME_TOL)
        while fifo[0][0] <= horizon:
            _, x, y, z = fifo.popleft()
            self._sum[0] -= x
            self._sum[1] -= y
            self._sum[2] -= z
        self._last_t = t
        self._updates += 1
        if self._updates % _RESUM_EVERY == 0:
            self._resum()

    def _largest_gap(self):
        """Return the largest gap in the window, its start edge to the first sample included."""
        times = [s[0] for s in self._fifo]
        largest = times[0] - (times[-1] - self.buffer_seconds)
        for earlier, later in zip(times, times[1:]):
            largest = max(largest, later - earlier)
        return largest

    def _resum(self):
        """Recompute the running sums exactly from the FIFO."""
        self._sum = [math.fsum(s[1 + i] for s in self._fifo) for i in range(3)]

    def _ratio(self, q):
        """Return ``|q - static| / |static|``, NaN when either is missing."""
        if self._static is None or q is None or not self._static_norm:
            return math.nan
        s = self._static
        return _norm((q[0] - s[0], q[1] - s[1], q[2] - s[2])) / self._static_norm

    def _event(self, reason, t, mean, ratio, detail):
        """Disarm and return a ForceEvent."""
        # Every event stops the arm once: the monitor disarms and waits for a new move.
        self._armed = False
        return ForceEvent(reason=reason, time=t, static=self._static, mean=mean,
                          ratio=ratio, peak=self._peak, detail=detail)
