"""PoseNet: the −dnn variant's 6-DoF pose regressor (instead of PnP).

Interface:

- ``PoseNet(channels=(16, 32, 64, 128, 256, 256, 256, 256, 6), scale=0.01, trans_scale=1.0)``:
  9 convolutional layers — 8 stride-2 convs with ReLU (kernels 7, 5, 3, …)
  and a final 1×1 conv to 6 channels — then a global average.
- ``size_divisor = 1``: any H, W (strided convs with 'same' padding).
- ``forward(img_t, img_t1) -> pose6 (B, 6)``: RGB float32 in [0, 1]
  ``(B, 3, H, W)`` each (concatenated inside, normalised inside);
  ``pose6 = (rx, ry, rz, tx, ty, tz)``: axis-angle rotation (radians) and
  translation (metres, once trained with metric stereo depth), describing ``T_t1_t``
  (points of camera t → camera t+1). The rotation is the network's output × ``scale``
  (0.01, as in SfMLearner); the translation × ``trans_scale`` (1.0): a street camera moves
  about 1 m a frame, which an output scaled by 0.01 would need outputs near 100 to reach
  (an lr-5e-4 Adam moves the last bias by about 5e-4 a step: a PoseNet with 0.01 on all six
  did no better than the median pose after 900 steps of L_p).
- ``forward_matrix(img_t, img_t1) -> T_t1_t (B, 4, 4)``: the exportable
  network + :func:`pose_vec_to_mat`.
- :func:`pose_vec_to_mat` ``(B, 6) -> (B, 4, 4)``: Rodrigues, differentiable,
  branch-free (stable at zero rotation), ONNX-exportable.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .common import check_pair, conv

__all__ = ["PoseNet", "pose_vec_to_mat"]


def pose_vec_to_mat(pose6: Tensor) -> Tensor:
    """``(B, 6)`` ``(rx, ry, rz, tx, ty, tz)`` → ``T (B, 4, 4)`` = ``[[R, t], [0, 0, 0, 1]]``.

    ``R = I + A·[w]× + Bc·[w]×²`` with θ = |w|, ``A = sin θ/θ`` and
    ``Bc = (1 − cos θ)/θ² = ½ (sin(θ/2)/(θ/2))²`` — the half-angle form has no
    cancellation, and θ is floored at 1e-8 inside the square root, so the map
    is smooth (and exact to float rounding) at w = 0.
    """
    if pose6.dim() != 2 or pose6.shape[1] != 6:
        raise ValueError(f"pose_vec_to_mat: expected (B, 6), got {tuple(pose6.shape)}")
    w = pose6[:, :3]
    t = pose6[:, 3:]
    wx, wy, wz = w[:, 0:1], w[:, 1:2], w[:, 2:3]  # (B, 1) each
    theta = torch.sqrt((w * w).sum(dim=1, keepdim=True) + 1e-16)
    a = torch.sin(theta) / theta
    half = 0.5 * theta
    s = torch.sin(half) / half
    bc = 0.5 * s * s
    zero = torch.zeros_like(wx)
    # skew matrix rows, (B, 9) row-major
    k = torch.cat([zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], dim=1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=pose6.dtype, device=pose6.device).reshape(1, 3, 3)
    r = eye + a.reshape(-1, 1, 1) * k + bc.reshape(-1, 1, 1) * torch.matmul(k, k)
    top = torch.cat([r, t.reshape(-1, 3, 1)], dim=2)  # (B, 3, 4)
    bottom = torch.cat([zero, zero, zero, torch.ones_like(wx)], dim=1).reshape(-1, 1, 4)
    return torch.cat([top, bottom], dim=1)


class PoseNet(nn.Module):
    """SfMLearner-style pose CNN for the −dnn variant; see the module docstring."""

    size_divisor = 1

    def __init__(
        self, channels: tuple[int, ...] = (16, 32, 64, 128, 256, 256, 256, 256, 6), scale: float = 0.01,
        trans_scale: float = 1.0,
    ) -> None:
        super().__init__()
        if len(channels) != 9 or channels[-1] != 6:
            raise ValueError(f"PoseNet: need 9 layer widths ending in 6, got {channels}")
        kernels = (7, 5, 3, 3, 3, 3, 3, 3)
        layers = []
        c = 6
        for ch, k in zip(channels[:-1], kernels):
            layers.append(conv(c, ch, k, 2))
            c = ch
        self.features = nn.Sequential(*layers)
        self.pred = nn.Conv2d(c, 6, 1)
        nn.init.normal_(self.pred.weight, std=1e-3)
        nn.init.zeros_(self.pred.bias)
        self.scale = float(scale)
        self.trans_scale = float(trans_scale)
        self.register_buffer(
            "out_scale", torch.tensor([self.scale] * 3 + [self.trans_scale] * 3).reshape(1, 6), persistent=False
        )
        self.channels = tuple(channels)

    def forward(self, img_t: Tensor, img_t1: Tensor) -> Tensor:
        """``pose6 (B, 6)`` = (rx, ry, rz, tx, ty, tz) of ``T_t1_t``."""
        check_pair("PoseNet", img_t, img_t1)
        x = (torch.cat([img_t, img_t1], dim=1) - 0.45) * (1.0 / 0.225)
        p = self.pred(self.features(x))  # (B, 6, h, w)
        return p.mean(dim=(2, 3)) * self.out_scale

    def forward_matrix(self, img_t: Tensor, img_t1: Tensor) -> Tensor:
        """``T_t1_t (B, 4, 4)``: the network and :func:`pose_vec_to_mat` in one graph."""
        return pose_vec_to_mat(self(img_t, img_t1))
