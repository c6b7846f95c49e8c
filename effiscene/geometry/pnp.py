"""Camera pose from optical flow and depth: PnP-RANSAC + Levenberg-Marquardt (numpy + OpenCV).

The 3-D points are frame t's pixels lifted with frame t's depth (camera-t
frame); their 2-D observations in frame t+1 are ``x + F^o(x)``. The PnP
solution maps camera-t points into camera t+1, i.e. it is ``T_t1_t``
directly (docs/DESIGN.md §2, ``T_(t+1←t)``), metric because the depth is.

Failures (too few points or inliers, a degenerate configuration, any OpenCV
error) never raise: they return the identity with ``valid=False``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import check_K

__all__ = ["PnPResult", "pnp_from_flow", "select_points", "explained_share", "PNP_ITERATIONS"]

#: Fewest correspondences handed to RANSAC at all (EPnP needs >= 4, LM >= 6 for stability).
MIN_POINTS = 6
#: RANSAC iterations at most (OpenCV stops earlier at 99 % confidence). 100 until 2026-12-24: on
#: a layered scene whose static points were 37 % of PnP's, 100 draws missed them (models/README.md).
PNP_ITERATIONS = 300
#: The rival pose (:func:`pnp_from_flow`): tried when the first leaves this share of the points
#: unexplained; judged on a grid of this step, a pixel explained within this many pixels.
RIVAL_MIN_SHARE = 0.25
RIVAL_GRID = 4
RIVAL_TOL_PX = 1.0
#: RANSAC draws for the rival. A rival worth having is a coherent set of at least
#: ``RIVAL_MIN_SHARE`` of the points, found in few draws; scattered outliers (a classical flow's
#: mismatches) have none and would use every draw: 25 ms on the bench frame with 300.
RIVAL_ITERATIONS = 100


@dataclass(frozen=True)
class PnPResult:
    """Result of :func:`pnp_from_flow`.

    Attributes:
        T_t1_t: ``(4, 4)`` float64 pose mapping camera-t points into camera t+1
            (identity when ``valid`` is False).
        inliers: number of correspondences within ``reproj_px`` of the final pose.
        n_points: number of correspondences given to RANSAC.
        valid: False when the pose could not be estimated (too few points or
            inliers, or a solver failure).
    """

    T_t1_t: np.ndarray = field(default_factory=lambda: np.eye(4))
    inliers: int = 0
    n_points: int = 0
    valid: bool = False


def _failed(n_points: int = 0, inliers: int = 0) -> PnPResult:
    return PnPResult(np.eye(4), int(inliers), int(n_points), False)


def select_points(
    flow: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    step: int = 4,
    max_depth: float = 80.0,
    max_points: int = 4000,
) -> tuple[np.ndarray, np.ndarray]:
    """3-D/2-D correspondences for PnP on a grid subsample of valid pixels.

    A pixel qualifies when ``0 < depth <= max_depth``, depth and flow are
    finite, and ``mask`` (if given) is True. The grid starts at ``step // 2``;
    if more than ``max_points`` pixels qualify, the step is enlarged until at
    most ``max_points`` remain.

    Args:
        flow: ``(H, W, 2)`` optical flow t → t+1 (pixels).
        depth: ``(H, W)`` depth of frame t (metres).
        K: ``(3, 3)`` intrinsics at this resolution.
        mask: optional ``(H, W)`` bool, e.g. fb-consistent and/or static pixels.
        step: initial grid step in pixels (>= 1).
        max_depth: farthest depth used (metres).
        max_points: cap on the number of correspondences.

    Returns:
        ``(object_points (N, 3) float64 in camera t, image_points (N, 2) float64 in frame t+1)``.
    """
    flow = np.asarray(flow)
    depth = np.asarray(depth)
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise ValueError(f"flow must have shape (H, W, 2), got {flow.shape}")
    if depth.shape != flow.shape[:2]:
        raise ValueError(f"depth must have shape {flow.shape[:2]} (H, W) like flow, got {depth.shape}")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != flow.shape[:2]:
            raise ValueError(f"mask must have shape {flow.shape[:2]} (H, W) like flow, got {mask.shape}")
        mask = mask.astype(bool, copy=False)
    K = check_K(K)
    step = int(step)
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    max_points = max(int(max_points), MIN_POINTS)

    while True:
        # Validity is evaluated on the subsampled grid only: PnP uses nothing
        # else, and a full-image mask would cost as much as the solve.
        o = step // 2
        d_s = depth[o::step, o::step]
        f_s = flow[o::step, o::step]
        with np.errstate(invalid="ignore"):
            sub = np.isfinite(d_s) & (d_s > 0) & (d_s <= max_depth)
            sub &= np.isfinite(f_s[..., 0]) & np.isfinite(f_s[..., 1])
        if mask is not None:
            sub &= mask[o::step, o::step]
        n = int(np.count_nonzero(sub))
        if n <= max_points:
            break
        step = max(step + 1, int(math.ceil(step * math.sqrt(n / max_points))))
    ii, jj = np.nonzero(sub)
    ii = ii * step + o
    jj = jj * step + o
    d = depth[ii, jj].astype(np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    yn = (ii - cy) / fy
    xn = (jj - cx - s * yn) / fx
    obj = np.stack([xn * d, yn * d, d], axis=1)
    f = flow[ii, jj].astype(np.float64)
    img = np.stack([jj + f[:, 0], ii + f[:, 1]], axis=1)
    return obj, img


def _reproj_err(obj, img, K, rvec, tvec) -> np.ndarray:
    R, _ = cv2.Rodrigues(rvec)
    P = obj @ R.T + tvec.reshape(1, 3)
    z = P[:, 2]
    q = P @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = q[:, :2] / q[:, 2:3]
        err = np.linalg.norm(pix - img, axis=1)
    return np.where(z > 0, err, np.inf)


def _solve(obj: np.ndarray, img: np.ndarray, K: np.ndarray, reproj_px: float, iterations: int, min_inliers: int,
           seed: int, flags: int) -> tuple[np.ndarray, np.ndarray, int] | int:
    """RANSAC + LM on correspondences: ``(rvec, tvec, inliers)``, or the inlier count of a failure."""
    cv2.setRNGSeed(int(seed))
    out = cv2.solvePnPRansac(
        obj,
        img,
        K,
        None,
        iterationsCount=int(iterations),
        reprojectionError=float(reproj_px),
        confidence=0.99,
        flags=int(flags),
    )
    # Classic flavour: (ok, rvec, tvec, inliers); OpenCV 5 USAC flavour:
    # (ok, cameraMatrix, rvec, tvec, inliers).
    if len(out) == 5:
        ok, _, rvec, tvec, inl = out
    else:
        ok, rvec, tvec, inl = out
    if not ok or inl is None or rvec is None or tvec is None:
        return 0
    inl = np.asarray(inl).reshape(-1)
    if inl.size < min_inliers:
        return int(inl.size)
    rvec = np.asarray(rvec, np.float64).reshape(3, 1)
    tvec = np.asarray(tvec, np.float64).reshape(3, 1)
    if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
        return int(inl.size)
    n_ransac = int(np.count_nonzero(_reproj_err(obj, img, K, rvec, tvec) <= reproj_px))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-12)
    r2, t2 = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec.copy(), tvec.copy(), criteria=criteria)
    r2 = np.asarray(r2, np.float64).reshape(3, 1)
    t2 = np.asarray(t2, np.float64).reshape(3, 1)
    if np.isfinite(r2).all() and np.isfinite(t2).all():
        n2 = int(np.count_nonzero(_reproj_err(obj, img, K, r2, t2) <= reproj_px))
        if n2 >= n_ransac:
            rvec, tvec, n_ransac = r2, t2, n2
    if n_ransac < min_inliers:
        return n_ransac
    return rvec, tvec, n_ransac


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(rvec)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = tvec.reshape(3)
    return T


def explained_share(flow: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray,
                    step: int = RIVAL_GRID, tol_px: float = RIVAL_TOL_PX) -> float:
    """The share of frame t's pixels with a depth (any depth, on a ``step`` grid) whose rigid flow
    under ``T`` agrees with ``flow`` within ``tol_px``: how much of the image the camera motion ``T``
    explains. Pixels without a finite positive depth or flow are left out; 0 when none is left.

    The rigid flow is :func:`effiscene.geometry.flow.rigid_flow` on the grid itself: grid pixel
    ``(i, j)`` is full pixel ``(o + step·i, o + step·j)``, so the grid's intrinsics are K with
    ``fx, fy`` and the skew over ``step`` and the centre moved by ``−o`` first, and its flow is
    the full flow over ``step``."""
    from .flow import rigid_flow

    s, o = int(step), int(step) // 2
    d = np.asarray(depth, np.float32)[o::s, o::s]
    f = np.asarray(flow, np.float32)[o::s, o::s]
    K = check_K(K)
    K_grid = np.array([[K[0, 0] / s, K[0, 1] / s, (K[0, 2] - o) / s], [0.0, K[1, 1] / s, (K[1, 2] - o) / s],
                       [0.0, 0.0, 1.0]])
    with np.errstate(invalid="ignore"):
        known = np.isfinite(d) & (d > 0) & np.isfinite(f).all(axis=-1)
    n = int(np.count_nonzero(known))
    if n == 0:
        return 0.0
    rf, valid = rigid_flow(d, T, K_grid)
    with np.errstate(invalid="ignore"):
        agree = known & valid & (np.hypot(s * rf[..., 0] - f[..., 0], s * rf[..., 1] - f[..., 1]) <= tol_px)
    return float(np.count_nonzero(agree)) / float(n)


def pnp_from_flow(
    flow: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    step: int = 4,
    reproj_px: float = 1.0,
    iterations: int = PNP_ITERATIONS,
    min_inliers: int = 20,
    max_depth: float = 80.0,
    seed: int = 0,
    max_points: int = 4000,
    flags: int = cv2.SOLVEPNP_EPNP,
    rival: bool = True,
) -> PnPResult:
    """Estimate ``T_t1_t`` from flow + depth: ``cv2.solvePnPRansac`` then ``cv2.solvePnPRefineLM``.

    RANSAC takes the motion most correspondences agree with. Where a moving object holds more of
    them than the static scene (a near, textured layer against a far or plain background), that is
    the object's. So when the first pose leaves at least :data:`RIVAL_MIN_SHARE` of the points
    unexplained (and at least ``min_inliers`` of them), RANSAC runs again on those (at most
    :data:`RIVAL_ITERATIONS` draws; the rival must itself hold that share of the points), and of
    the two poses the one whose rigid flow agrees with ``flow`` over the larger share of the image
    (:func:`explained_share`: every pixel with a depth, far ones included) is kept: the camera's
    motion moves the whole static scene, an object's only the object.

    Args:
        flow: ``(H, W, 2)`` optical flow t → t+1 in pixels (u right, v down).
        depth: ``(H, W)`` metric depth of frame t.
        K: ``(3, 3)`` intrinsics at this resolution.
        mask: optional ``(H, W)`` bool of pixels allowed (fb-consistent, static...).
        step: grid subsample step (enlarged to respect ``max_points``).
        reproj_px: RANSAC inlier threshold in pixels.
        iterations: RANSAC iterations (at most; OpenCV stops at 99 % confidence).
        min_inliers: fewer inliers than this → invalid.
        max_depth: farthest depth used, metres.
        seed: seed for OpenCV's RNG (``cv2.setRNGSeed``), so results repeat.
        max_points: cap on correspondences, which bounds the RANSAC and LM cost.
        flags: minimal solver for RANSAC (``SOLVEPNP_EPNP`` default; ``SOLVEPNP_SQPNP`` works too).
        rival: try the second pose on the first one's outliers (above); False: the first pose.

    Returns:
        :class:`PnPResult`; identity and ``valid=False`` on any failure (never raises
        for bad data; raises ``ValueError`` only for wrongly shaped arguments).
    """
    obj, img = select_points(flow, depth, K, mask=mask, step=step, max_depth=max_depth, max_points=max_points)
    K = check_K(K)
    n = int(obj.shape[0])
    min_inliers = max(int(min_inliers), MIN_POINTS)
    if n < min_inliers:
        return _failed(n)
    try:
        first = _solve(obj, img, K, reproj_px, iterations, min_inliers, seed, flags)
        if isinstance(first, int):
            return _failed(n, first)
        rvec, tvec, n_inl = first
        T = _pose(rvec, tvec)
        rest = _reproj_err(obj, img, K, rvec, tvec) > reproj_px
        n_rest = int(np.count_nonzero(rest))
        if rival and n_rest >= max(min_inliers, RIVAL_MIN_SHARE * n):
            second = _solve(obj[rest], img[rest], K, reproj_px, min(int(iterations), RIVAL_ITERATIONS),
                            max(min_inliers, int(math.ceil(RIVAL_MIN_SHARE * n))), seed, flags)
            if not isinstance(second, int):
                T2 = _pose(second[0], second[1])
                if explained_share(flow, depth, K, T2) > explained_share(flow, depth, K, T):
                    T, n_inl = T2, second[2]
        return PnPResult(T, n_inl, n, True)
    except (cv2.error, np.linalg.LinAlgError, FloatingPointError, ValueError, TypeError):
        return _failed(n)
