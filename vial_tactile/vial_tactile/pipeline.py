"""Contact tracking on DIGIT tactile images, as the paper's "Tactile and Visual Feedback" method.

The steps, each a plain function so that it can be tested alone:

1. ``difference_image``: the mean absolute difference between a frame ``i`` and every
   reference frame ``s`` in ``R`` (taken with the gripper open, nothing touching the gel),
   ``delta = 1/|R| * sum |s - i|``.
2. ``normalise``: min-max normalisation of ``delta`` to [0, 1].
3. ``threshold``: binary image, 1 where the normalised difference is >= ``t``.
4. ``contact_regions``: Suzuki border following (``cv2.findContours``), the area of each
   polygon by Green's theorem (``cv2.contourArea``), small regions dropped, each region's
   centre as the mean of its polygon's vertices (the paper's equation) and its tilt.

``ContactTracker`` strings them together for a stream of frames of one sensor and adds what the
paper's insertion loop needs: a neutral position taken after the grasp and the deviation from
it. It also adds one guard the paper does not have, a floor on ``max(delta)``: min-max
normalisation stretches any image to [0, 1], pure sensor noise included, so the normalised
image alone cannot tell a frame without contact from one with contact.

Beyond the paper, the slip: how far the contact region's ends inside the image moved along the
sensor's vertical axis since the neutral position (``region_ends``, ``TrackResult.slip``). A
vial pushed up in the grasp by a rim slides along its own axis; its pressed band then keeps
its place across the sensor, and only the end of the band (the vial's top edge, when the
grasp puts it inside the image) shows the slide, one pixel per pixel.

Image conventions: frames are uint8 RGB arrays of shape (H, W, 3), row 0 at the top. Image x
is the column index (W axis), image y the row index (H axis, pointing down). "Across the
sensor" is image x: a normalised position of 0 is the left image edge (column 0) and 1 the
right edge (column W - 1), as the paper's calibration section defines it. The "sensor's
vertical axis" is image y.

Pure numpy and OpenCV: no rclpy.
"""

from dataclasses import dataclass, field
import math
from typing import List, Optional, Tuple

import cv2
import numpy as np

# Channel count of a DIGIT frame (rgb8, DESIGN.md section 4).
CHANNELS = 3

# A uint16 accumulator holds the sum of this many absolute differences of uint8 images
# (65535 // 255); more references than this accumulate in int32 instead.
_UINT16_MAX_REFERENCES = 65535 // 255


class TrackerError(Exception):
    """Base class of the errors raised by this module."""


class NoReferenceError(TrackerError):
    """A frame was processed before any reference frames were set."""


class FrameError(TrackerError, ValueError):
    """A frame (or reference set) is not a uint8 (H, W, 3) image of the expected size."""


class NoContactError(TrackerError):
    """A neutral position was asked for while the sensor shows no contact."""


@dataclass(frozen=True)
class TrackerParams:
    """Parameters of the contact tracking pipeline.

    Attributes:
        threshold: the paper's ``t`` (0 <= t <= 1) applied to the min-max normalised
            difference image. The paper gives no value; 0.5 keeps the pixels that differ by at
            least half the frame's peak difference, which holds a pressed vial's band (peak
            70 or more grey levels in the simulated DIGIT) and drops noise (about 8 levels
            mean, 21-24 at its maximum over a 320x240 frame with 5 references).
        min_area: regions whose polygon area (Green's theorem, px^2) is below this are dropped
            (the paper's "excessively small regions"). 50 px^2 is about 0.2 mm^2 at the
            simulated DIGIT's 62.5 um pixel pitch: far below a vial's contact band (thousands
            of px^2), well above the specks that noise leaves above threshold (0 to a few px^2).
        min_peak_delta: absolute floor on ``max(delta)`` in grey levels (0-255, the mean
            absolute difference over references and colour channels). A frame whose peak
            difference is below it is reported without contact, whatever the normalised image
            shows. Why 30: with TACTO's DIGIT noise (Gaussian, std 7 of 255, per pixel and
            channel) a contact-free 320x240 frame peaks at 21-24 against 5 references, 22-27
            against 3 and 27-32 against a single one (measured on ur5_driver_sim's simulated
            DIGIT), while a vial pressed 0.4 mm into the gel peaks at 70 or more. With a
            single reference the floor alone is marginal and ``min_area`` does the rest: use
            several references. Raise it for a noisier sensor, lower it for lighter contacts.

    """

    threshold: float = 0.5
    min_area: float = 50.0
    min_peak_delta: float = 30.0

    def __post_init__(self):
        """Refuse values outside their documented ranges."""
        for name in ('threshold', 'min_area', 'min_peak_delta'):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f'TrackerParams.{name} must be a finite number, got {value!r}')
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(
                f'TrackerParams.threshold must lie in [0, 1] (the paper\'s t), '
                f'got {self.threshold}')
        if self.min_area < 0.0:
            raise ValueError(f'TrackerParams.min_area must be >= 0 px^2, got {self.min_area}')
        if self.min_peak_delta < 0.0:
            raise ValueError(
                f'TrackerParams.min_peak_delta must be >= 0 grey levels, '
                f'got {self.min_peak_delta}')


# eq=False: the polygon array would make the generated == ambiguous (bool of an array).
@dataclass(frozen=True, eq=False)
class ContactRegion:
    """One contact region: a polygon from border following and what is derived from it.

    Attributes:
        polygon: (N, 2) vertices (x, y) in pixels, in border-following order (int32 from
            ``contact_regions``).
        area: polygon area in px^2 by Green's theorem. The polygon runs through the centres of
            the region's boundary pixels, so it is smaller than the pixel count by about half
            a pixel all round (a disc of radius r px: about pi * (r - 0.5)^2).
        centre: (x, y) in pixels, the mean of the polygon's vertices (the paper's equation).
            It is not the area centroid: vertices are spread along the boundary, so a region
            whose boundary is longer on one side has its centre pulled that way.
        area_centroid: (x, y) in pixels, the area centroid (m10/m00) of the polygon, for
            comparison; equal to ``centre`` for shapes symmetric about both axes.
        tilt: angle in radians of the region's principal (long) axis from the sensor's
            vertical axis (image y), in (-pi/2, pi/2]; positive when the axis's upper end
            leans towards +x (the right, towards normalised position 1). Meaningless for a
            region as wide as it is long.

    """

    polygon: np.ndarray
    area: float
    centre: Tuple[float, float]
    area_centroid: Tuple[float, float]
    tilt: float


@dataclass(frozen=True)
class TrackResult:
    """What ``ContactTracker.process`` finds in one frame.

    Attributes:
        in_contact: True when at least one region survived the filters.
        position_normalized: x of the largest region's centre divided by (W - 1), in [0, 1]
            across the sensor (0 = left edge); None without contact.
        centre_px: (x, y) of the largest region's centre in pixels; None without contact.
        area: the largest region's area in px^2; 0.0 without contact.
        region_count: number of regions that survived the area filter.
        tilt: the largest region's tilt in radians (see ``ContactRegion.tilt``); None without
            contact.
        deviation: ``position_normalized`` minus the neutral position (normalised units);
            None without contact or while no neutral position is set.
        slip: how far the largest region's ends moved along image y since the neutral
            position, in the units of ``deviation`` (pixels / (W - 1): square pixels, so the
            calibration's slope maps it to metres too); positive towards +y (down the image).
            The mean over the ends that lay inside the image at the neutral position (not on
            its border); an end since pushed onto the border counts there, a lower bound of
            its shift. None without contact, without a neutral position, or when no end of
            the neutral region lay inside the image (a band across the whole sensor).
        peak_delta: ``max(delta)`` in grey levels, the value checked against
            ``TrackerParams.min_peak_delta``.
        regions: every surviving region, largest first.

    """

    in_contact: bool
    position_normalized: Optional[float]
    centre_px: Optional[Tuple[float, float]]
    area: float
    region_count: int
    tilt: Optional[float]
    deviation: Optional[float]
    peak_delta: float
    regions: List[ContactRegion] = field(default_factory=list)
    slip: Optional[float] = None


def _check_image(image, name):
    """Return ``image`` if it is a uint8 (H, W, 3) array, else raise FrameError."""
    if not isinstance(image, np.ndarray):
        raise FrameError(f'{name} must be a numpy array, got {type(image).__name__}')
    if image.dtype != np.uint8:
        raise FrameError(f'{name} must have dtype uint8 (rgb8), got {image.dtype}')
    if image.ndim != 3 or image.shape[2] != CHANNELS:
        raise FrameError(
            f'{name} must have shape (H, W, {CHANNELS}) (rgb8), got shape {image.shape}')
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise FrameError(f'{name} is empty, shape {image.shape}')
    return image


def _check_references(references):
    """Return the reference frames as a list after checking they are usable together."""
    # list() also splits a stacked (K, H, W, 3) array into its K frames.
    refs = list(references)
    if not refs:
        raise NoReferenceError('no reference frames: at least one contact-free frame is needed')
    for k, ref in enumerate(refs):
        _check_image(ref, f'reference frame {k}')
    shape = refs[0].shape
    for k, ref in enumerate(refs[1:], start=1):
        if ref.shape != shape:
            raise FrameError(
                f'reference frames must all have one size: frame 0 is {shape}, '
                f'frame {k} is {ref.shape}')
    return refs


def difference_image(frame, references):
    """Return the mean absolute difference of ``frame`` from the references (the paper's delta).

    ``delta = 1/|R| * sum over s in R of |s - i|``, per pixel, and also averaged over the three
    colour channels so that ``delta`` is one grey level image (0-255).

    Args:
        frame: uint8 (H, W, 3) image ``i``.
        references: non-empty sequence of uint8 (H, W, 3) images ``R`` (or one (K, H, W, 3)
            array), the same size as ``frame``.

    Returns:
        float32 (H, W) array.

    Raises:
        NoReferenceError: when ``references`` is empty.
        FrameError: when an image is not uint8 (H, W, 3) or the sizes differ.

    """
    _check_image(frame, 'frame')
    refs = _check_references(references)
    if refs[0].shape != frame.shape:
        raise FrameError(
            f'frame has shape {frame.shape} but the references have {refs[0].shape}')
    return _difference(frame, refs)


def _difference(frame, refs):
    """Compute ``difference_image`` on inputs already checked (the tracker's hot path)."""
    # Integer accumulation of cv2.absdiff results is exact and several times faster than
    # float arithmetic on (H, W, 3) arrays; the one division happens in the channel mix.
    acc_dtype = np.uint16 if len(refs) <= _UINT16_MAX_REFERENCES else np.int32
    acc = np.zeros(frame.shape, dtype=acc_dtype)
    tmp = np.empty(frame.shape, dtype=np.uint8)
    for ref in refs:
        cv2.absdiff(frame, ref, dst=tmp)
        np.add(acc, tmp, out=acc)
    mix = np.full((1, CHANNELS), 1.0 / (CHANNELS * len(refs)), dtype=np.float32)
    # cv2.transform with a 1x3 matrix sums the channels with weights 1/(3|R|): the mean over
    # references and colour channels in one pass, giving a (H, W) float32 image.
    delta = cv2.transform(acc.astype(np.float32), mix)
    return delta.reshape(frame.shape[:2])


def normalise(delta):
    """Min-max normalise ``delta`` to [0, 1], the paper's delta-hat.

    A flat image (max == min) has no contrast to stretch and comes back as all zeros, not a
    division by zero.

    Args:
        delta: 2-D float array.

    Returns:
        float32 array of the same shape.

    """
    delta = np.asarray(delta, dtype=np.float32)
    if delta.ndim != 2 or delta.size == 0:
        raise FrameError(f'delta must be a non-empty 2-D array, got shape {delta.shape}')
    lo, hi, _, _ = cv2.minMaxLoc(delta)
    if not hi > lo:
        return np.zeros_like(delta)
    # A division, not a multiplication by the reciprocal: the peak comes out exactly 1, so
    # that t = 1 still keeps it.
    return (delta - np.float32(lo)) / np.float32(hi - lo)


def threshold(delta_hat, t):
    """Return the paper's binary image: 1 where ``delta_hat >= t``, else 0.

    Args:
        delta_hat: 2-D normalised difference image.
        t: threshold, 0 <= t <= 1.

    Returns:
        uint8 array of 0 and 1, the shape of ``delta_hat``.

    """
    if not 0.0 <= t <= 1.0:
        raise ValueError(f'threshold t must lie in [0, 1], got {t}')
    return (np.asarray(delta_hat) >= t).astype(np.uint8)


def region_from_polygon(polygon):
    """Describe one polygon: area, vertex-mean centre, area centroid and tilt.

    Args:
        polygon: (N, 2) or OpenCV (N, 1, 2) integer or float vertices (x, y) in pixels.

    Returns:
        ContactRegion.

    """
    pts = np.asarray(polygon).reshape(-1, 2)
    if pts.shape[0] == 0:
        raise ValueError('a polygon needs at least one vertex')
    # OpenCV's contour functions take int32 or float32 points only.
    integral = np.issubdtype(pts.dtype, np.integer)
    contour = pts.astype(np.int32 if integral else np.float32)
    area = float(cv2.contourArea(contour))
    centre = pts.mean(axis=0, dtype=np.float64)
    moments = cv2.moments(contour)
    if moments['m00'] > 0.0:
        area_centroid = (moments['m10'] / moments['m00'], moments['m01'] / moments['m00'])
        mu20, mu02, mu11 = moments['mu20'], moments['mu02'], moments['mu11']
    else:
        # A polygon without area (a line or a point): the area moments vanish, so fall back
        # to the vertices' own second moments, which still give a line's direction.
        area_centroid = (float(centre[0]), float(centre[1]))
        d = contour.astype(np.float64) - centre
        mu20, mu02, mu11 = (d[:, 0] ** 2).sum(), (d[:, 1] ** 2).sum(), (d[:, 0] * d[:, 1]).sum()
    # Principal axis of the second moments, as an angle from image y. With y pointing down,
    # an axis whose upper end leans to +x has mu11 < 0, hence the sign; atan2 of the doubled
    # angle puts the long axis in (-pi/2, pi/2] and needs no special case for mu20 == mu02.
    tilt = 0.5 * math.atan2(-2.0 * mu11, mu02 - mu20)
    if tilt <= -math.pi / 2:
        tilt += math.pi
    return ContactRegion(
        polygon=contour,
        area=area,
        centre=(float(centre[0]), float(centre[1])),
        area_centroid=(float(area_centroid[0]), float(area_centroid[1])),
        tilt=float(tilt))


def contact_regions(binary, min_area):
    """Find the contact regions of a binary image, largest first.

    Outer borders only (``RETR_EXTERNAL``): a hole inside a contact (a ring-shaped contact)
    belongs to it. Every border pixel is kept as a vertex (``CHAIN_APPROX_NONE``), as the
    paper's vertex-mean centre needs: a compressed chain would weight straight runs less.

    Args:
        binary: 2-D uint8 image, non-zero = contact.
        min_area: regions with a polygon area (px^2) below this are dropped.

    Returns:
        list of ContactRegion sorted by area, largest first.

    """
    binary = np.asarray(binary)
    if binary.ndim != 2:
        raise FrameError(f'binary image must be 2-D, got shape {binary.shape}')
    if binary.dtype != np.uint8:
        binary = (binary != 0).astype(np.uint8)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    regions = []
    for contour in contours:
        # Area first: it is cheap and drops most noise specks before the moments are taken.
        if cv2.contourArea(contour) < min_area:
            continue
        regions.append(region_from_polygon(contour))
    regions.sort(key=lambda r: r.area, reverse=True)
    return regions


def region_ends(region, height, margin=1):
    """Return (top, bottom): the region's extreme rows, each None when on the image border.

    ``top`` is the smallest y of the region's polygon and ``bottom`` the largest; an end
    within ``margin`` rows of the image's top (row 0) or bottom (row ``height - 1``) is cut by
    the border, not an end of the contact, and is None.
    """
    top, bottom = _extremes(region)
    return (top if top > margin else None,
            bottom if bottom < height - 1 - margin else None)


def _extremes(region):
    """(smallest, largest) y of a region's polygon."""
    ys = region.polygon[:, 1]
    return float(ys.min()), float(ys.max())


class ContactTracker:
    """Track the contact of one DIGIT sensor over a stream of frames.

    Typical use in the paper's tactile modality: ``set_references`` with frames taken while
    the gripper is open, grasp, ``set_neutral`` (now, or averaged over the next few frames),
    then ``process`` each frame during the descent and stop when ``abs(deviation)`` passes a
    threshold.
    """

    def __init__(self, params=None):
        """Create a tracker with ``params`` (``TrackerParams()`` defaults when None)."""
        self._params = params if params is not None else TrackerParams()
        if not isinstance(self._params, TrackerParams):
            raise TypeError(
                f'params must be a TrackerParams, got {type(self._params).__name__}')
        self._refs = None
        self._neutral = None
        self._neutral_ends = (None, None)
        self._neutral_pending = 0
        self._neutral_samples = []
        self._last = None

    @property
    def params(self):
        """The ``TrackerParams`` in use."""
        return self._params

    @property
    def has_references(self):
        """True once reference frames are set."""
        return self._refs is not None

    @property
    def frame_shape(self):
        """(H, W, 3) of the references, or None before they are set."""
        return None if self._refs is None else self._refs[0].shape

    @property
    def neutral(self):
        """The neutral normalised position, or None while none is set (or still averaging)."""
        return self._neutral

    @property
    def last_result(self):
        """The last ``TrackResult``, or None before the first frame."""
        return self._last

    def set_references(self, frames):
        """Set the contact-free reference frames ``R``; clears the neutral position.

        Args:
            frames: non-empty sequence of uint8 (H, W, 3) frames, all of one size.

        Raises:
            NoReferenceError: when ``frames`` is empty.
            FrameError: when a frame is not uint8 (H, W, 3) or the sizes differ.

        """
        refs = _check_references(frames)
        if refs[0].shape[1] < 2:
            # The normalised position divides by W - 1.
            raise FrameError(
                f'reference frames must be at least 2 pixels wide, got shape {refs[0].shape}')
        # Copies: the caller's buffers (a ROS message's data, a reused camera buffer) may
        # change after this call, and the references must not.
        self._refs = [np.ascontiguousarray(ref).copy() for ref in refs]
        self.clear_neutral()
        self._last = None

    def clear_neutral(self):
        """Forget the neutral position (and any averaging in progress)."""
        self._neutral = None
        self._neutral_ends = (None, None)
        self._neutral_pending = 0
        self._neutral_samples = []

    @property
    def neutral_ends(self):
        """(top, bottom) rows of the neutral region's ends inside the image (None: none)."""
        return self._neutral_ends

    def set_neutral(self, num_frames=0):
        """Set the neutral contact position the deviation is measured from.

        Args:
            num_frames: 0 to take the position of the last processed frame now; N > 0 to
                average the positions of the next N frames in contact (``neutral`` stays None
                until they have been processed).

        Raises:
            NoContactError: when ``num_frames`` is 0 and the last frame showed no contact (or
                no frame was processed yet).

        """
        if not isinstance(num_frames, int) or num_frames < 0:
            raise ValueError(f'num_frames must be an int >= 0, got {num_frames!r}')
        self.clear_neutral()
        if num_frames == 0:
            if self._last is None or not self._last.in_contact:
                raise NoContactError(
                    'cannot set the neutral position: the last frame showed no contact '
                    '(grasp the vial and process a frame first)')
            self._neutral = self._last.position_normalized
            self._neutral_ends = region_ends(self._last.regions[0], self._refs[0].shape[0])
        else:
            self._neutral_pending = num_frames

    def process(self, frame):
        """Run the pipeline on one frame.

        Args:
            frame: uint8 (H, W, 3) frame of the size of the references.

        Returns:
            TrackResult.

        Raises:
            NoReferenceError: before ``set_references``.
            FrameError: when the frame is not uint8 (H, W, 3) or not the references' size.

        """
        if self._refs is None:
            raise NoReferenceError(
                'no reference frames: call set_references() with contact-free frames '
                '(gripper open) before process()')
        _check_image(frame, 'frame')
        if frame.shape != self._refs[0].shape:
            raise FrameError(
                f'frame has shape {frame.shape} but the references have '
                f'{self._refs[0].shape}: a different sensor or resolution')
        delta = _difference(frame, self._refs)
        peak = float(cv2.minMaxLoc(delta)[1])
        regions = []
        if peak >= self._params.min_peak_delta:
            binary = threshold(normalise(delta), self._params.threshold)
            regions = contact_regions(binary, self._params.min_area)
        result = self._result(regions, peak, frame.shape[1], frame.shape[0])
        self._last = result
        return result

    def _result(self, regions, peak, width, height):
        """Build the TrackResult from the surviving regions and update the neutral average."""
        if not regions:
            return TrackResult(
                in_contact=False, position_normalized=None, centre_px=None, area=0.0,
                region_count=0, tilt=None, deviation=None, peak_delta=peak, regions=[])
        best = regions[0]
        position = best.centre[0] / (width - 1)
        if self._neutral_pending > 0:
            self._neutral_samples.append((position, region_ends(best, height)))
            self._neutral_pending -= 1
            if self._neutral_pending == 0:
                self._neutral = float(np.mean([p for p, _ in self._neutral_samples]))
                ends = [e for _, e in self._neutral_samples]
                # An end counts only if it was inside the image in every sample.
                self._neutral_ends = tuple(
                    None if any(e[k] is None for e in ends) else
                    float(np.mean([e[k] for e in ends])) for k in (0, 1))
                self._neutral_samples = []
        deviation = None if self._neutral is None else position - self._neutral
        return TrackResult(
            in_contact=True, position_normalized=position, centre_px=best.centre,
            area=best.area, region_count=len(regions), tilt=best.tilt, deviation=deviation,
            peak_delta=peak, regions=regions, slip=self._slip(best, width))

    def _slip(self, region, width):
        if self._neutral is None:
            return None
        shifts = [now - then for now, then in zip(_extremes(region), self._neutral_ends)
                  if then is not None]
        if not shifts:
            return None
        return float(np.mean(shifts)) / (width - 1)
