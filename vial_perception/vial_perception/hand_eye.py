"""Hand-eye calibration of the wrist camera with a ChArUco board (eye-in-hand). No rclpy.

Frames: ``base`` (base_link), ``tool`` (tool0, the flange), ``cam``
(camera_color_optical_frame), ``board`` (the ChArUco pattern's frame as OpenCV defines it:
origin at the pattern's top-left corner, x along its columns, y down its rows, z into the
board). ``T_a_b`` is frame b's pose in frame a. Per view i the arm reports ``A_i = T_base_tool``
and the image gives ``C_i = T_cam_board`` (``solvePnP``); the unknowns are the mount
``X = T_tool_cam`` and the board on the bench ``B = T_base_board``, with ``A_i X C_i = B``
for every view (the board does not move).

The solution, in three steps:

1. **Closed form**: ``cv2.calibrateHandEye`` on the views' motions (AX = XB). Its five
   methods are all computed and compared (:func:`compare_methods`); the one whose X leaves
   the least scatter of the board's pose across views starts step 2.
2. **Joint refinement**: X and B together by Levenberg-Marquardt on the reprojection error
   of every detected corner in every view (:func:`refine`). The closed forms minimise
   algebraic errors of motion pairs; this minimises the image error the detector actually
   makes, with all views at once, so the result no longer depends on which closed form
   started it (measured in the tests: the five agree to micrometres after refinement).
3. **Residuals** (:func:`residuals`): the reprojection RMS (px) of the refined model, and the
   scatter of the board's pose over the views when each view's own ``solvePnP`` is used with
   the refined X (mm and degrees). A good calibration has both small; :func:`refusals`
   names what is not.

The view plan (:func:`plan_views`) puts the camera on a cone around the board's normal
through its centre, looking at the centre, at several tilts and azimuths and rolls about
the optical axis: hand-eye needs rotations about at least two non-parallel axes (Tsai and
Lenz, 1989), and the larger the rotations the better the translation is determined.

The calibration file (:func:`write_calibration`, :func:`load_calibration`) holds X as
``mount_xyz`` / ``mount_rpy`` (the convention of rack_detector's ``camera_mount_*``), the
camera it was made with (size and intrinsics: a file from another camera is refused), the
residuals and the number of views.
"""

import dataclasses
import datetime
import math
import os
import pathlib
import tempfile

import cv2
import numpy as np
import yaml

from vial_perception import geometry

FILE_FORMAT = 'vial_perception/hand_eye_calibration'
FILE_VERSION = 1
PARENT_FRAME = 'tool0'
CHILD_FRAME = 'camera_color_optical_frame'

# cv2.calibrateHandEye's methods, by the names used in logs and files.
METHODS = {
    'tsai': cv2.CALIB_HAND_EYE_TSAI,            # Tsai and Lenz 1989: rotation first
    'park': cv2.CALIB_HAND_EYE_PARK,            # Park and Martin 1994: Lie-group least squares
    'horaud': cv2.CALIB_HAND_EYE_HORAUD,        # Horaud and Dornaika 1995: quaternions
    'andreff': cv2.CALIB_HAND_EYE_ANDREFF,      # Andreff et al. 1999: linear, simultaneous
    'daniilidis': cv2.CALIB_HAND_EYE_DANIILIDIS,  # Daniilidis 1999: dual quaternions
}

# Refusal thresholds (defaults of the tool; each is an option there).
MIN_VIEWS = 6                  # views with the board detected
MIN_CORNERS = 10               # ChArUco corners a view needs to count
MAX_REPROJECTION_PX = 0.5      # RMS over every corner of every view, refined model
MAX_SCATTER_MM = 0.5           # RMS of the board position over the views
MAX_SCATTER_DEG = 0.2          # RMS of the board orientation over the views
MIN_ROTATION_DEG = 15.0        # largest rotation between two views at least this
MIN_AXIS_SPREAD = 0.2          # second / first singular value of the relative rotation axes


class CalibrationError(RuntimeError):
    """The calibration could not go on or its result is refused; the message says why."""


class BoardNotSeen(CalibrationError):
    """A frame in which the board was not found well enough to use."""


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used: unreadable, malformed, another camera."""


# --- board --------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class BoardSpec:
    """A printed ChArUco board: squares (columns, rows), lengths [m], ArUco dictionary."""

    squares: tuple
    square_length: float
    marker_length: float
    dictionary: str

    @classmethod
    def from_mapping(cls, data, what='board'):
        """Build from a mapping (a board file); CalibrationFileError naming the fault."""
        if not isinstance(data, dict):
            raise CalibrationFileError(f'{what}: expected a mapping, got {data!r}')
        try:
            squares = tuple(int(n) for n in data['squares'])
            square, marker = float(data['square_length']), float(data['marker_length'])
            dictionary = str(data['dictionary'])
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationFileError(
                f'{what}: needs squares [columns, rows], square_length, marker_length and '
                f'dictionary ({e})') from None
        if len(squares) != 2 or min(squares) < 3:
            raise CalibrationFileError(f'{what}: squares must be two counts of 3 or more, got '
                                       f'{list(squares)}')
        if not (math.isfinite(square) and math.isfinite(marker) and 0 < marker < square):
            raise CalibrationFileError(f'{what}: need 0 < marker_length < square_length, got '
                                       f'{marker:g} and {square:g} m')
        if not dictionary.startswith('DICT_') or not hasattr(cv2.aruco, dictionary):
            raise CalibrationFileError(f'{what}: {dictionary!r} is not a cv2.aruco dictionary')
        return cls(squares, square, marker, dictionary)

    def board(self):
        """Return the ``cv2.aruco.CharucoBoard``."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square_length, self.marker_length,
                                      dictionary)

    @property
    def corner_count(self):
        """Inner chessboard corners of the board."""
        return (self.squares[0] - 1) * (self.squares[1] - 1)

    @property
    def centre(self):
        """The pattern's centre in the board frame [m]."""
        return np.array([self.squares[0] * self.square_length / 2.0,
                         self.squares[1] * self.square_length / 2.0, 0.0])


def _read_yaml(path, what):
    """The YAML document of a file; CalibrationFileError naming ``what`` and the fault."""
    try:
        with open(path, encoding='utf-8') as stream:
            return yaml.safe_load(stream)
    except OSError as e:
        raise CalibrationFileError(f'{what} {path}: {e.strerror}') from None
    except yaml.YAMLError as e:
        raise CalibrationFileError(f'{what} {path} is not valid YAML: {e}') from None


def load_board(path):
    """Read a board file (YAML: squares, square_length, marker_length, dictionary)."""
    return BoardSpec.from_mapping(_read_yaml(path, 'board file'), f'board file {path}')


# --- camera -------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: image size [px], K (3x3), distortion coefficients (OpenCV order)."""

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray

    @classmethod
    def from_values(cls, width, height, k, d=()):
        """Build from camera_info's fields (k: 9 values row-major); ValueError if unusable."""
        K = np.asarray(k, dtype=np.float64).reshape(-1)
        if K.size != 9 or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0:
            raise ValueError(f'camera intrinsics missing or invalid (k = {list(K)})')
        dist = np.asarray(d, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(dist)):
            raise ValueError(f'camera distortion not finite: {list(dist)}')
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f'camera image size {width} x {height} is not valid')
        return cls(int(width), int(height), K.reshape(3, 3), dist)

    def same_camera(self, other):
        """True when ``other`` has this size, camera matrix and distortion."""
        return (self.width, self.height) == (other.width, other.height) and \
            np.array_equal(self.K, other.K) and np.array_equal(self.dist, other.dist)

    def summary(self):
        """What a calibration file records of the camera."""
        K = self.K
        return {'width': self.width, 'height': self.height, 'fx': float(K[0, 0]),
                'fy': float(K[1, 1]), 'cx': float(K[0, 2]), 'cy': float(K[1, 2])}


# --- detection ----------------------------------------------------------------------------

@dataclasses.dataclass
class BoardView:
    """The board in one frame: corners (ids, image and board points) and its pose."""

    ids: np.ndarray            # (N,) ChArUco corner ids
    image_points: np.ndarray   # (N, 2) px
    object_points: np.ndarray  # (N, 3) board frame [m]
    T_cam_board: np.ndarray    # 4x4, from solvePnP
    rms: float                 # reprojection RMS of this view's own pose [px]


def detect_board(spec, gray, intrinsics, min_corners=MIN_CORNERS, board=None):
    """Find the board in a grey image and estimate its pose in the camera frame.

    Raises:
        BoardNotSeen: no marker in view, fewer than ``min_corners`` ChArUco corners, corners
            on one line (no pose), or a pose the image does not support.

    """
    board = board if board is not None else spec.board()
    gray = np.asarray(gray)
    if gray.ndim != 2:
        raise ValueError(f'detect_board needs a grey image, got shape {gray.shape}')
    if gray.shape != (intrinsics.height, intrinsics.width):
        raise BoardNotSeen(f'the image is {gray.shape[1]} x {gray.shape[0]}, the camera info '
                           f'{intrinsics.width} x {intrinsics.height}')
    corners, ids, markers, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if markers is None or len(markers) == 0:
        raise BoardNotSeen('board not in view: no ArUco marker of the board detected')
    count = 0 if ids is None else len(ids)
    if count < min_corners:
        raise BoardNotSeen(f'board partly seen: {count} of {spec.corner_count} corners '
                           f'({len(markers)} markers); a view needs {min_corners}')
    if board.checkCharucoCornersCollinear(ids):
        raise BoardNotSeen(f'the {count} corners seen lie on one line: no pose')
    obj, img = board.matchImagePoints(corners, ids)
    obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
    # IPPE is the planar target's own solver (no initial guess); LM then polishes it.
    ok, rvec, tvec = cv2.solvePnP(obj, img, intrinsics.K, intrinsics.dist,
                                  flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise BoardNotSeen(f'solvePnP found no board pose from {count} corners')
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intrinsics.K, intrinsics.dist, rvec, tvec)
    T = _transform(rvec, tvec)
    if T[2, 3] <= 0:
        raise BoardNotSeen('the board pose found lies behind the camera')
    rms = _rms(_project(obj, T, intrinsics) - img)
    return BoardView(ids=ids.reshape(-1), image_points=img, object_points=obj, T_cam_board=T,
                     rms=rms)


# --- the solver ---------------------------------------------------------------------------

def _transform(rvec, tvec):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def _vector(T):
    return np.concatenate([cv2.Rodrigues(np.asarray(T[:3, :3], dtype=np.float64))[0].ravel(),
                           T[:3, 3]])


def _project(points, T_cam_points, intrinsics):
    rvec = cv2.Rodrigues(np.asarray(T_cam_points[:3, :3], dtype=np.float64))[0]
    out, _ = cv2.projectPoints(points, rvec, T_cam_points[:3, 3], intrinsics.K,
                               intrinsics.dist)
    return out.reshape(-1, 2)


def _rms(errors):
    errors = np.asarray(errors).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum(errors ** 2, axis=1)))) if len(errors) else math.nan


def solve_closed_form(tool_poses, board_poses, method='park'):
    """Return X = T_tool_cam from cv2.calibrateHandEye (``tool_poses``: A_i, ``board_poses``: C_i).

    Raises:
        CalibrationError: fewer than 3 views, an unknown method, or no finite solution.

    """
    if method not in METHODS:
        raise CalibrationError(f'unknown hand-eye method {method!r} (one of {list(METHODS)})')
    if len(tool_poses) < 3 or len(tool_poses) != len(board_poses):
        raise CalibrationError(f'a closed form needs 3 views or more, got {len(tool_poses)}')
    R, t = cv2.calibrateHandEye(
        [A[:3, :3] for A in tool_poses], [A[:3, 3] for A in tool_poses],
        [C[:3, :3] for C in board_poses], [C[:3, 3] for C in board_poses],
        method=METHODS[method])
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, np.asarray(t).reshape(3)
    if not np.all(np.isfinite(X)) or abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise CalibrationError(f'{method}: no solution (the views may be too alike)')
    return X


def board_in_base(tool_poses, X, board_poses):
    """Return each view's board pose in base_link, ``A_i X C_i``."""
    return [A @ X @ C for A, C in zip(tool_poses, board_poses)]


def mean_pose(poses):
    """Return the mean of rigid poses: mean translation, the mean matrix's nearest rotation."""
    poses = list(poses)
    M = np.mean([T[:3, :3] for T in poses], axis=0)
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, np.mean([T[:3, 3] for T in poses], axis=0)
    return out


def pose_scatter(poses):
    """Return the RMS deviation of poses from their mean: (translation [m], rotation [rad])."""
    mean = mean_pose(poses)
    dt = [np.linalg.norm(T[:3, 3] - mean[:3, 3]) for T in poses]
    dr = [rotation_angle(mean[:3, :3].T @ T[:3, :3]) for T in poses]
    return float(np.sqrt(np.mean(np.square(dt)))), float(np.sqrt(np.mean(np.square(dr))))


def rotation_angle(R):
    """Return the angle of a rotation matrix [rad]."""
    return math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0)))


def reprojection_errors(X, B, tool_poses, views, intrinsics):
    """Return each view's (N, 2) image errors of the model ``C_i = X^-1 A_i^-1 B``."""
    iX = geometry.invert(X)
    return [_project(v.object_points, iX @ geometry.invert(A) @ B, intrinsics) - v.image_points
            for A, v in zip(tool_poses, views)]


def refine(X, B, tool_poses, views, intrinsics, iterations=30):
    """Refine X and B together on the reprojection error of every corner (Levenberg-Marquardt).

    Returns (X, B, rms) with rms in px. The Jacobian is taken by central differences of the
    12 parameters (rotation vectors and translations of X and B): 25 projections per view
    and iteration, a few milliseconds here.
    """
    def unpack(p):
        return _transform(p[0:3], p[3:6]), _transform(p[6:9], p[9:12])

    def residual(p):
        Xp, Bp = unpack(p)
        return np.concatenate([e.ravel() for e in
                               reprojection_errors(Xp, Bp, tool_poses, views, intrinsics)])

    p = np.concatenate([_vector(X), _vector(B)])
    r = residual(p)
    cost = float(r @ r)
    damping = 1e-3
    step = np.array([1e-7] * 3 + [1e-7] * 3 + [1e-7] * 3 + [1e-7] * 3)
    for _ in range(iterations):
        J = np.empty((r.size, 12))
        for k in range(12):
            d = np.zeros(12)
            d[k] = step[k]
            J[:, k] = (residual(p + d) - residual(p - d)) / (2.0 * step[k])
        H, g = J.T @ J, J.T @ r
        improved = False
        for _ in range(10):
            delta = np.linalg.solve(H + damping * np.diag(np.diag(H)), -g)
            trial = residual(p + delta)
            trial_cost = float(trial @ trial)
            if trial_cost < cost:
                p, r, improved = p + delta, trial, True
                converged = cost - trial_cost < 1e-12 * max(cost, 1e-30)
                cost = trial_cost
                damping = max(damping / 10.0, 1e-9)
                break
            damping *= 10.0
        if not improved or converged:
            break
    Xr, Br = unpack(p)
    return Xr, Br, math.sqrt(cost / max(1, r.size // 2))


@dataclasses.dataclass
class Residuals:
    """How well a mount explains the views."""

    reprojection_px: float     # RMS over every corner, refined model (X, B)
    worst_view_px: float       # the worst view's RMS, refined model
    scatter_mm: float          # RMS of the board position A_i X C_i over the views
    scatter_deg: float         # RMS of the board orientation over the views
    views: int
    corners: int


def residuals(X, B, tool_poses, views, intrinsics):
    """Return the :class:`Residuals` of mount X (and board B) over the views."""
    errors = reprojection_errors(X, B, tool_poses, views, intrinsics)
    dt, dr = pose_scatter(board_in_base(tool_poses, X, [v.T_cam_board for v in views]))
    return Residuals(reprojection_px=_rms(np.concatenate(errors)),
                     worst_view_px=max(_rms(e) for e in errors),
                     scatter_mm=1000.0 * dt, scatter_deg=math.degrees(dr),
                     views=len(views), corners=int(sum(len(v.ids) for v in views)))


def view_diversity(tool_poses):
    """Return (largest rotation between two views [deg], spread of their rotation axes).

    The spread is the second singular value over the first of the unit axes of the relative
    rotations larger than 2 degrees: 0 when every motion turns about one axis (the mount's
    translation along it is then undetermined), 1 for axes in every direction of a plane.
    """
    largest, axes = 0.0, []
    for i, Ai in enumerate(tool_poses):
        for Aj in tool_poses[i + 1:]:
            R = Ai[:3, :3].T @ Aj[:3, :3]
            angle = rotation_angle(R)
            largest = max(largest, angle)
            if angle > math.radians(2.0):
                v = cv2.Rodrigues(R)[0].ravel()
                axes.append(v / np.linalg.norm(v))
    if len(axes) < 2:
        return math.degrees(largest), 0.0
    s = np.linalg.svd(np.asarray(axes), compute_uv=False)
    return math.degrees(largest), float(s[1] / s[0])


def compare_methods(tool_poses, views):
    """Return {method: MethodResult} of every closed form (a failed one has X None).

    Seen here: OpenCV 5.1's Andreff refuses these views ("determinant(R) is null" in its
    rotation normalisation); the four others agree to a few micrometres.
    """
    C = [v.T_cam_board for v in views]
    out = {}
    for name in METHODS:
        try:
            X = solve_closed_form(tool_poses, C, name)
        except (CalibrationError, cv2.error) as e:
            message = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
            out[name] = MethodResult(None, math.nan, math.nan, message)
            continue
        dt, dr = pose_scatter(board_in_base(tool_poses, X, C))
        out[name] = MethodResult(X, 1000.0 * dt, math.degrees(dr), '')
    return out


@dataclasses.dataclass
class MethodResult:
    """One closed form's mount and the board scatter it leaves (before refinement)."""

    X: np.ndarray
    scatter_mm: float
    scatter_deg: float
    error: str


@dataclasses.dataclass
class Solution:
    """A solved mount: X, the board's pose, the residuals, the closed forms compared."""

    X: np.ndarray
    B: np.ndarray
    residuals: Residuals
    initial_method: str
    methods: dict       # {method: MethodResult}, before the refinement
    rotation_deg: float
    axis_spread: float


def solve(tool_poses, views, intrinsics):
    """Solve for the mount from the views (closed forms compared, then the joint refinement).

    Raises:
        CalibrationError: fewer than 3 views or no closed form found a solution.

    """
    if len(views) < 3:
        raise CalibrationError(f'too few views: {len(views)} with the board detected; the '
                               'solver needs 3 at the very least')
    methods = compare_methods(tool_poses, views)
    usable = {k: v for k, v in methods.items() if v.X is not None}
    if not usable:
        raise CalibrationError('no hand-eye method found a solution: the views are too alike')
    start = min(usable, key=lambda k: usable[k].scatter_mm)
    X0 = usable[start].X
    B0 = mean_pose(board_in_base(tool_poses, X0, [v.T_cam_board for v in views]))
    X, B, _ = refine(X0, B0, tool_poses, views, intrinsics)
    rotation, spread = view_diversity(tool_poses)
    return Solution(X=X, B=B, residuals=residuals(X, B, tool_poses, views, intrinsics),
                    initial_method=start, methods=methods, rotation_deg=rotation,
                    axis_spread=spread)


@dataclasses.dataclass(frozen=True)
class Limits:
    """The refusal thresholds (module defaults)."""

    min_views: int = MIN_VIEWS
    max_reprojection_px: float = MAX_REPROJECTION_PX
    max_scatter_mm: float = MAX_SCATTER_MM
    max_scatter_deg: float = MAX_SCATTER_DEG
    min_rotation_deg: float = MIN_ROTATION_DEG
    min_axis_spread: float = MIN_AXIS_SPREAD


def refusals(solution, limits=Limits()):
    """Return the reasons not to use a solution (empty when it is good)."""
    r, out = solution.residuals, []
    if r.views < limits.min_views:
        out.append(f'too few views: {r.views} with the board detected, {limits.min_views} '
                   'needed')
    if solution.rotation_deg < limits.min_rotation_deg or \
            solution.axis_spread < limits.min_axis_spread:
        out.append(f'poses too alike: the views turn by {solution.rotation_deg:.1f} deg at '
                   f'most (need {limits.min_rotation_deg:g}) about axes of spread '
                   f'{solution.axis_spread:.2f} (need {limits.min_axis_spread:g})')
    if not r.reprojection_px <= limits.max_reprojection_px:
        out.append(f'reprojection error {r.reprojection_px:.3f} px over the limit '
                   f'{limits.max_reprojection_px:g} px')
    if not r.scatter_mm <= limits.max_scatter_mm:
        out.append(f'board position scatter {r.scatter_mm:.3f} mm over the limit '
                   f'{limits.max_scatter_mm:g} mm')
    if not r.scatter_deg <= limits.max_scatter_deg:
        out.append(f'board orientation scatter {r.scatter_deg:.4f} deg over the limit '
                   f'{limits.max_scatter_deg:g} deg')
    return out


def mount_error(X, X_true):
    """Return (translation error [m], rotation error [rad]) of X against the true mount."""
    D = geometry.invert(X_true) @ X
    return float(np.linalg.norm(X[:3, 3] - X_true[:3, 3])), rotation_angle(D[:3, :3])


# --- the view plan ------------------------------------------------------------------------

# (tilt from the board's normal, azimuth about it, roll about the optical axis) [deg]: the
# straight-down view and two rolled ones, four views tilted 20 deg and four tilted 30 deg,
# each rolled a little the other way, so that no two motions share an axis.
DEFAULT_VIEWS = ((0, 0, 0), (0, 0, 30), (0, 0, -30),
                 (20, 0, 15), (20, 90, -15), (20, 180, 15), (20, 270, -15),
                 (30, 45, -15), (30, 135, 15), (30, 225, -15), (30, 315, 15))
DEFAULT_DISTANCE = 0.40   # [m] camera to board centre: the whole board in view at every roll


def plan_views(B, spec, T_base_cam_start, distance=DEFAULT_DISTANCE, views=DEFAULT_VIEWS):
    """Return camera poses in base_link that look at the board's centre (4x4 each).

    ``B``: the board's (estimated) pose in base_link; ``T_base_cam_start``: the camera where
    the board was first seen; its image x axis, laid on the board's plane, is the zero of
    azimuth and roll, so that the plan keeps the start view's orientation at zero tilt.
    """
    centre = (B @ np.append(spec.centre, 1.0))[:3]
    normal = -B[:3, 2]                      # the board's z points into it
    x_ref = T_base_cam_start[:3, 0] - normal * float(T_base_cam_start[:3, 0] @ normal)
    if np.linalg.norm(x_ref) < 1e-6:
        raise CalibrationError('the start camera looks along the board plane: no plan')
    u = x_ref / np.linalg.norm(x_ref)
    v = np.cross(normal, u)
    out = []
    for tilt, azimuth, roll in views:
        t, a, r = (math.radians(value) for value in (tilt, azimuth, roll))
        direction = math.sin(t) * (math.cos(a) * u + math.sin(a) * v) + math.cos(t) * normal
        position = centre + distance * direction
        z = -direction                      # the optical axis looks at the centre
        x0 = u - z * float(u @ z)
        x0 /= np.linalg.norm(x0)
        y0 = np.cross(z, x0)
        x = math.cos(r) * x0 + math.sin(r) * y0
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, position
        out.append(T)
    return out


# --- the calibration file -----------------------------------------------------------------

def _check_finite(values, what, path):
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise CalibrationFileError(f'{path}: {what} must be 3 numbers, got {values!r}') from None
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise CalibrationFileError(f'{path}: {what} must be 3 finite numbers, got {values!r}')
    return out


def write_calibration(path, X, intrinsics, solution=None, extra=None):
    """Write the mount X to ``path`` (YAML), atomically: a failed write leaves the old file.

    Raises:
        CalibrationError: X is not a finite rigid transform (nothing is written).

    """
    X = np.asarray(X, dtype=np.float64)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)) or \
            not np.allclose(X[:3, :3] @ X[:3, :3].T, np.eye(3), atol=1e-6):
        raise CalibrationError('refusing to write a mount that is not a finite rigid transform')
    path = pathlib.Path(path).expanduser()
    data = {
        'format': FILE_FORMAT, 'version': FILE_VERSION,
        'parent_frame': PARENT_FRAME, 'child_frame': CHILD_FRAME,
        'mount_xyz': [float(v) for v in X[:3, 3]],
        'mount_rpy': [float(v) for v in geometry.rpy_from_matrix(X[:3, :3])],
        'camera': intrinsics.summary(),
        'created': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
    }
    if solution is not None:
        r = solution.residuals
        data['residuals'] = {
            'reprojection_px': round(r.reprojection_px, 4),
            'worst_view_px': round(r.worst_view_px, 4),
            'board_scatter_mm': round(r.scatter_mm, 4),
            'board_scatter_deg': round(r.scatter_deg, 5),
            'views': r.views, 'corners': r.corners,
        }
        data['method'] = f'{solution.initial_method} closed form, refined on reprojection'
    data.update(extra or {})
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'w', encoding='utf-8') as stream:
            stream.write('# Hand-eye calibration of the wrist camera (vial_calibrate_hand_eye): '
                         'tool0 -> camera_color_optical_frame,\n# mount_rpy with R = Rz Ry Rx, '
                         "as rack_detector's camera_mount_xyz / camera_mount_rpy.\n")
            yaml.safe_dump(data, stream, sort_keys=False)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_calibration(path, intrinsics=None, tolerance_px=0.5):
    """Read a calibration file; return (X 4x4, the file's data).

    With ``intrinsics``, refuse a file made with another camera: another image size, or a
    focal length or principal point more than ``tolerance_px`` away.

    Raises:
        CalibrationFileError: unreadable, not YAML, another format or version, a missing or
            non-finite value, or another camera; the message names the file and the fault.

    """
    data = _read_yaml(path, 'hand-eye calibration')
    if not isinstance(data, dict) or data.get('format') != FILE_FORMAT:
        raise CalibrationFileError(f'{path} is not a hand-eye calibration (format: '
                                   f'{FILE_FORMAT})')
    if data.get('version') != FILE_VERSION:
        raise CalibrationFileError(f'{path}: version {data.get("version")!r}, this code reads '
                                   f'{FILE_VERSION}')
    if data.get('parent_frame') != PARENT_FRAME or data.get('child_frame') != CHILD_FRAME:
        raise CalibrationFileError(f'{path}: calibrates {data.get("parent_frame")} -> '
                                   f'{data.get("child_frame")}, not {PARENT_FRAME} -> '
                                   f'{CHILD_FRAME}')
    xyz = _check_finite(data.get('mount_xyz'), 'mount_xyz', path)
    rpy = _check_finite(data.get('mount_rpy'), 'mount_rpy', path)
    camera = data.get('camera')
    if not isinstance(camera, dict):
        raise CalibrationFileError(f'{path}: no camera section (which camera was calibrated?)')
    if intrinsics is not None:
        check_camera(camera, intrinsics, path, tolerance_px)
    return geometry.transform(xyz, rpy), data


def check_camera(camera, intrinsics, path, tolerance_px=0.5):
    """Refuse a calibration file's camera section that is not ``intrinsics``' camera."""
    now = intrinsics.summary()
    try:
        size = (int(camera['width']), int(camera['height']))
        values = {k: float(camera[k]) for k in ('fx', 'fy', 'cx', 'cy')}
    except (KeyError, TypeError, ValueError):
        raise CalibrationFileError(f'{path}: its camera section lacks width, height, fx, fy, '
                                   'cx or cy') from None
    if size != (now['width'], now['height']):
        raise CalibrationFileError(f'{path} was made with a {size[0]} x {size[1]} camera, this '
                                   f'one is {now["width"]} x {now["height"]}')
    for key, value in values.items():
        if not abs(value - now[key]) <= tolerance_px:
            raise CalibrationFileError(
                f'{path} was made with another camera: {key} {value:g} px there, '
                f'{now[key]:g} px in this camera_info')
