"""Odometry: absolute trajectory error on 5-frame snippets (SfMLearner).

Protocol (docs/DESIGN.md §4; Zhou et al. 2017, ``compute_ate``): the trajectories
are camera-to-world poses ``T_w_k`` of the left camera for frames
``0 … N−1`` (KITTI ``poses/SS.txt`` convention). For every window of 5
consecutive frames ``i … i+4`` (``N − 4`` snippets, stride 1):

1. both trajectories are re-expressed in the snippet's first camera,
   ``T_k' = T_w_i⁻¹ · T_w_(i+k)``, so the first frames coincide (their
   translations are 0: SfMLearner's "offset" alignment) and the choice of
   world frame does not matter;
2. with ``p_k``, ``g_k`` the translations of ``T_k'`` (prediction, GT), the
   least-squares scale is ``s = Σ_k g_k·p_k / Σ_k p_k·p_k`` (``s = 0`` when
   the prediction does not move);
3. ``ATE_i = sqrt(Σ_k ‖s·p_k − g_k‖²) / 5``  — note: the root of the *sum*,
   divided by the snippet length, exactly as SfMLearner's code computes it
   (not an RMSE over the frames).

The result is the mean and the (population, ddof = 0) standard deviation of
``ATE_i`` over snippets, in metres.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ate_5frame", "snippet_ate", "SNIPPET"]

SNIPPET = 5


def _check_traj(name: str, T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 3 and T.shape[1:] == (3, 4):
        bottom = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (T.shape[0], 1, 4))
        T = np.concatenate([T, bottom], axis=1)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{name} must be (N, 4, 4) poses, got shape {T.shape}")
    return T


def snippet_ate(pred_xyz: np.ndarray, gt_xyz: np.ndarray) -> float:
    """SfMLearner's ATE of one snippet of translations.

    Args:
        pred_xyz: ``(L, 3)`` predicted positions relative to the snippet's
            first camera (row 0 is the first frame).
        gt_xyz: ``(L, 3)`` GT positions in the same frame.

    Returns:
        ``sqrt(Σ‖s·p − g‖²) / L`` with ``s = Σ g·p / Σ p·p`` after shifting the
        prediction so that its first position equals the GT's.
    """
    p = np.asarray(pred_xyz, dtype=np.float64)
    g = np.asarray(gt_xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or g.shape != p.shape:
        raise ValueError(f"pred_xyz and gt_xyz must both be (L, 3), got {p.shape} and {g.shape}")
    p = p + (g[0] - p[0])
    pp = float(np.sum(p * p))
    s = float(np.sum(g * p)) / pp if pp > 0 else 0.0
    return float(np.sqrt(np.sum((s * p - g) ** 2)) / g.shape[0])


def ate_5frame(pred_abs: np.ndarray, gt_abs: np.ndarray) -> tuple[float, float]:
    """Mean and std of the 5-frame-snippet ATE (module docstring).

    Args:
        pred_abs: ``(N, 4, 4)`` predicted camera-to-world poses (``(N, 3, 4)``
            accepted), e.g. chained from the pairwise ``T_t1_t`` as
            ``T_w_(k+1) = T_w_k · T_t1_t⁻¹``.
        gt_abs: ``(N, 4, 4)`` GT camera-to-world poses, same N.

    Returns:
        ``(mean, std)`` in metres over the ``N − 4`` snippets.
    """
    P = _check_traj("pred_abs", pred_abs)
    G = _check_traj("gt_abs", gt_abs)
    if P.shape[0] != G.shape[0]:
        raise ValueError(f"pred_abs and gt_abs must have the same N, got {P.shape} and {G.shape}")
    n = P.shape[0]
    if n < SNIPPET:
        raise ValueError(f"ate_5frame needs at least {SNIPPET} poses, got shape {P.shape}")
    errs = []
    for i in range(n - SNIPPET + 1):
        p_rel = np.linalg.inv(P[i]) @ P[i : i + SNIPPET]
        g_rel = np.linalg.inv(G[i]) @ G[i : i + SNIPPET]
        errs.append(snippet_ate(p_rel[:, :3, 3], g_rel[:, :3, 3]))
    e = np.asarray(errs)
    return float(e.mean()), float(e.std())
