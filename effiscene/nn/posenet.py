"""PoseNet: the −dnn variant's 6-DoF pose regressor (instead of PnP).

Interface:

- ``PoseNet(arch="corr", norm="batch", channels=..., radius=4)``: convolutions with batch norm (folded
  into them at export) and ReLU, then a 1×1 conv to 6 channels and a global
  average. Two architectures:

  - ``"corr"`` (default): a siamese encoder (both images stacked in the batch;
    strided 7×7, 5×5, 3×3 convs to 1/8, then a linear 3×3 conv), the local
    correlation of the two 1/8 feature maps (radius ``radius`` = 4, ±32 input
    pixels; :func:`~effiscene.nn.common.local_correlation_band`), concatenated
    with image t's features and two channels of normalised pixel position
    (a pose is read from how the matches vary across the image), then four
    stride-2 convs. It learns L_p in about half the steps ``"stack"`` needs
    (docs/HISTORY.md).
  - ``"stack"``: SfMLearner's, the two images concatenated into 6 channels and
    eight stride-2 convs (kernels 7, 5, 3, …), channels ``channels``.

- ``size_divisor = 1``: any H, W (strided convs with 'same' padding).
- ``forward(img_t, img_t1) -> pose6 (B, 6)``: RGB float32 in [0, 1]
  ``(B, 3, H, W)`` each (concatenated inside, normalised inside);
  ``pose6 = (rx, ry, rz, tx, ty, tz)``: axis-angle rotation (radians) and
  translation (metres, once trained with metric stereo depth), describing ``T_t1_t``
  (points of camera t → camera t+1).
- **Output prior**: ``pose6 = raw · out_scale + out_bias``, two persistent
  ``(1, 6)`` buffers (saved with the weights, constants of the exported graph).
  They start as SfMLearner's scaling (0.01 on the rotation, 1 on the
  translation, no bias); :meth:`PoseNet.set_output_prior` sets them to the
  median and spread of the poses to be learnt, so that the untrained network
  already predicts the median pose and every output is in units of its own
  spread. The trainer does so from the pose targets when L_p trains a fresh
  PoseNet (:mod:`effiscene.train.trainer`). Why (docs/HISTORY.md): without
  batch norm and this prior the network stayed at the median pose's loss
  through 2,500 steps of L_p; with both, it learns the rotation within 1,000.
- ``forward_matrix(img_t, img_t1) -> T_t1_t (B, 4, 4)``: the exportable
  network + :func:`pose_vec_to_mat`.
- :func:`pose_vec_to_mat` ``(B, 6) -> (B, 4, 4)``: Rodrigues, differentiable,
  branch-free (stable at zero rotation), ONNX-exportable.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .common import check_pair, conv, coords_x, coords_y, local_correlation_band

__all__ = ["ARCHS", "PoseNet", "pose_vec_to_mat"]

#: PoseNet architectures (``model.pose_arch``).
ARCHS = ("corr", "stack")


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
        self,
        arch: str = "corr",
        norm: str = "batch",
        channels: tuple[int, ...] = (16, 32, 64, 128, 256, 256, 256, 256, 6),
        radius: int = 4,
    ) -> None:
        super().__init__()
        if arch not in ARCHS:
            raise ValueError(f"PoseNet: arch must be one of {', '.join(ARCHS)}, got {arch!r}")
        self.arch, self.norm, self.radius = arch, norm, int(radius)
        if arch == "stack":
            if len(channels) != 9 or channels[-1] != 6:
                raise ValueError(f"PoseNet: need 9 layer widths ending in 6, got {channels}")
            layers, c = [], 6
            for ch, k in zip(channels[:-1], (7, 5, 3, 3, 3, 3, 3, 3)):
                layers.append(conv(c, ch, k, 2, norm=norm))
                c = ch
            self.features = nn.Sequential(*layers)
            self.channels = tuple(channels)
        else:
            enc = (16, 32, 64)
            self.encoder = nn.Sequential(
                conv(3, enc[0], 7, 2, norm=norm), conv(enc[0], enc[1], 5, 2, norm=norm),
                conv(enc[1], enc[2], 3, 2, norm=norm), conv(enc[2], enc[2], 3, 1, act=None),
            )
            head, c = [], (2 * self.radius + 1) ** 2 + enc[2] + 2
            for ch in (128, 256, 256, 256):
                head.append(conv(c, ch, 3, 2, norm=norm))
                c = ch
            self.features = nn.Sequential(*head)
            self.channels = enc + (128, 256, 256, 256, 6)
        self.pred = nn.Conv2d(c, 6, 1)
        nn.init.normal_(self.pred.weight, std=1e-3)
        nn.init.zeros_(self.pred.bias)
        self.register_buffer("out_scale", torch.tensor([[0.01] * 3 + [1.0] * 3]))
        self.register_buffer("out_bias", torch.zeros(1, 6))
        self.register_buffer("prior_set", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def set_output_prior(self, center: Sequence[float], spread: Sequence[float]) -> None:
        """Make the untrained output ``center`` (6,) and each unit of it ``spread`` (6,).

        ``spread`` entries must be positive (a pose component that never varies would get
        no gradient through its output).
        """
        c = torch.as_tensor(center, dtype=torch.float32).reshape(1, 6)
        s = torch.as_tensor(spread, dtype=torch.float32).reshape(1, 6)
        if not (torch.isfinite(c).all() and torch.isfinite(s).all() and (s > 0).all()):
            raise ValueError(f"PoseNet.set_output_prior: need finite centre and positive spread, got {c.tolist()}, {s.tolist()}")
        self.out_bias.copy_(c)
        self.out_scale.copy_(s)
        self.prior_set.fill_(True)

    def has_prior(self) -> bool:
        """Whether :meth:`set_output_prior` has set the prior (it is saved with the weights)."""
        return bool(self.prior_set)

    def forward(self, img_t: Tensor, img_t1: Tensor) -> Tensor:
        """``pose6 (B, 6)`` = (rx, ry, rz, tx, ty, tz) of ``T_t1_t``."""
        check_pair("PoseNet", img_t, img_t1)
        if self.arch == "stack":
            x = (torch.cat([img_t, img_t1], dim=1) - 0.45) * (1.0 / 0.225)
        else:
            b = img_t.shape[0]
            f = self.encoder((torch.cat([img_t, img_t1], dim=0) - 0.45) * (1.0 / 0.225))
            f1, f2 = f[:b], f[b:]
            gx, gy = coords_x(f1), coords_y(f1)  # (1, 1, 1, w), (1, 1, h, 1), 0-based
            gx = gx * (2.0 / gx.amax().clamp(min=1.0)) - 1.0  # −1 … 1 across the image
            gy = gy * (2.0 / gy.amax().clamp(min=1.0)) - 1.0
            ones = torch.ones_like(f1[:, :1])
            x = torch.cat([local_correlation_band(f1, f2, self.radius), f1, ones * gx, ones * gy], dim=1)
        p = self.pred(self.features(x))  # (B, 6, h, w)
        return p.mean(dim=(2, 3)) * self.out_scale + self.out_bias

    def forward_matrix(self, img_t: Tensor, img_t1: Tensor) -> Tensor:
        """``T_t1_t (B, 4, 4)``: the network and :func:`pose_vec_to_mat` in one graph."""
        return pose_vec_to_mat(self(img_t, img_t1))
