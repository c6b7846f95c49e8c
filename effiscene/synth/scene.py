"""Scene description and random street layouts for the synthetic data.

Frames (all right-handed, metres):

- **world**: x right, y *down* (gravity), z forward along the street; the
  ground is the plane y = 0, so points above it have y < 0.
- **camera**: x right, y down, z forward (docs/DESIGN.md §2). A camera is stored as
  ``T_wc`` (camera-to-world 4×4); the right camera of the rig is the left one
  shifted by +baseline along its own x axis.
- **object**: every box belongs to an object; object 0 is the static world
  (identity pose at all times), objects 1..k move rigidly. ``T_wo(time)`` is
  object-to-world at ``time`` (0 = frame t, 1 = frame t+1, k = k-th frame of
  an odometry sequence). A moving object's motion per frame is ``D`` in its
  own frame: ``T_wo(k) = T_wo(0) · D^k``.
- **box**: ``T_ob`` box-to-object; the box spans ``[-half, +half]`` on each
  of its axes.

Faces: each box has 6 faces, index ``2·axis + (0 for the −side, 1 for the
+side)``; the planes (ground split into road / sidewalk / verge strips, two
back walls, the end wall) are faces too. Each face carries its texture id,
texel size (metres per level-0 texel), texture offset, colour gain/bias and a
constant shade (Lambert from the face normal at time 0, so brightness of a
surface point never changes between views and times).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from effiscene.synth.textures import (
    GROUP_FACADE,
    GROUP_OBJECT,
    GROUP_ROAD,
    GROUP_SIDEWALK,
    TextureBank,
)

__all__ = [
    "KITTI_SIZE",
    "KITTI_K",
    "BASELINE",
    "Box",
    "Plane",
    "SceneObject",
    "Scene",
    "kitti_intrinsics",
    "rot_xyz",
    "make_T",
    "sample_pair_scene",
    "sample_odometry_scene",
]

KITTI_SIZE = (375, 1242)
#: KITTI 2015 P_rect_02 intrinsics at 375×1242.
KITTI_K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
BASELINE = 0.54

_LIGHT = np.array([0.35, -1.0, -0.45]) / np.linalg.norm([0.35, -1.0, -0.45])  # towards the sun


def kitti_intrinsics(size: tuple[int, int]) -> np.ndarray:
    """KITTI-like K (3, 3) float64 for an image of ``size = (H, W)``.

    KITTI's K at 375×1242 scaled with cv2.resize's pixel alignment
    (docs/ARCHITECTURE.md): ``fx' = sx·fx``, ``cx' = sx·(cx + 0.5) − 0.5``.
    """
    H, W = int(size[0]), int(size[1])
    if H < 8 or W < 8:
        raise ValueError(f"image size must be at least 8×8, got {size!r}")
    sx, sy = W / KITTI_SIZE[1], H / KITTI_SIZE[0]
    K = KITTI_K.copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return K


def rot_xyz(pitch: float, yaw: float, roll: float) -> np.ndarray:
    """Rotation (3, 3) = R_y(yaw) · R_x(pitch) · R_z(roll), angles in radians.

    Yaw turns about the (down) y axis: positive yaw turns +z towards +x.
    """
    cx, sx = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    cz, sz = np.cos(roll), np.sin(roll)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Ry @ Rx @ Rz


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4×4 rigid transform from R (3, 3) and t (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass
class FaceLook:
    """Appearance of one face (see module docstring)."""

    tex: int
    texel_m: float
    offset: tuple[float, float]
    gain: np.ndarray  # (3,)
    bias: np.ndarray  # (3,)
    shade: float = 1.0


@dataclass
class Box:
    """Oriented box: ``T_ob`` box-to-object, half sizes (3,), owning object id."""

    obj: int
    T_ob: np.ndarray
    half: np.ndarray
    looks: list[FaceLook]


@dataclass
class Plane:
    """Infinite plane ``n · X = c`` (world, static) with its texture axes.

    ``axes = (a_s, a_t)``: world unit vectors along texture columns / rows.
    ``kind`` is "ground", "wall" or "end"; the ground gets three faces (road,
    sidewalk, verge) chosen by the hit's distance to the road centre.
    """

    n: np.ndarray
    c: float
    axes: tuple[np.ndarray, np.ndarray]
    kind: str
    looks: list[FaceLook]


@dataclass
class SceneObject:
    """A rigid object: ``T_wo(k) = T0 · D^k`` (static: both identity)."""

    T0: np.ndarray = field(default_factory=lambda: np.eye(4))
    D: np.ndarray = field(default_factory=lambda: np.eye(4))

    def pose(self, time: int) -> np.ndarray:
        """Object-to-world 4×4 at integer ``time``."""
        return self.T0 @ np.linalg.matrix_power(self.D, int(time))


@dataclass
class Scene:
    """Everything the renderer needs, in the frames of the module docstring.

    ``road`` holds ``(x_centre, road_half, curb_half, lane_w)``: road surface
    for |x − x_centre| < road_half, sidewalk up to curb_half, verge beyond.
    """

    planes: list[Plane]
    boxes: list[Box]
    objects: list[SceneObject]
    road: tuple[float, float, float, float]

    # --- face tables -------------------------------------------------------
    def n_faces(self) -> int:
        return sum(len(p.looks) for p in self.planes) + 6 * len(self.boxes)

    def face_base(self) -> tuple[list[int], list[int]]:
        """First face id of each plane and of each box."""
        pb, bb, k = [], [], 0
        for p in self.planes:
            pb.append(k)
            k += len(p.looks)
        for _ in self.boxes:
            bb.append(k)
            k += 6
        return pb, bb

    def box_pose(self, i: int, time: int) -> np.ndarray:
        """Box-to-world 4×4 of box ``i`` at ``time``."""
        b = self.boxes[i]
        return self.objects[b.obj].pose(time) @ b.T_ob

    def face_tables(self, time: int) -> dict[str, np.ndarray]:
        """Per-face arrays at ``time`` for the shading pass.

        Returns a dict of: ``A (F, 2, 3)`` and ``b (F, 2)`` mapping a world point
        P to texture coordinates ``(s, t) = A·P + b`` in texels; ``normal (F, 3)``
        world unit normals; ``tex (F,)``; ``texel (F,)`` metres per texel;
        ``gain, bias (F, 3)``; ``shade (F,)``; ``obj (F,)`` owning object id.
        """
        F = self.n_faces()
        A = np.zeros((F, 2, 3))
        b = np.zeros((F, 2))
        normal = np.zeros((F, 3))
        tex = np.zeros(F, np.int64)
        texel = np.ones(F)
        gain = np.ones((F, 3))
        bias = np.zeros((F, 3))
        shade = np.ones(F)
        obj = np.zeros(F, np.int64)
        k = 0

        def put(k: int, look: FaceLook) -> None:
            tex[k], texel[k] = look.tex, look.texel_m
            gain[k], bias[k], shade[k] = look.gain, look.bias, look.shade

        for p in self.planes:
            for look in p.looks:
                put(k, look)
                A[k, 0] = p.axes[0] / look.texel_m
                A[k, 1] = p.axes[1] / look.texel_m
                b[k] = np.asarray(look.offset) / look.texel_m
                normal[k] = p.n
                k += 1
        for i, bx in enumerate(self.boxes):
            T = self.box_pose(i, time)
            R, c = T[:3, :3], T[:3, 3]
            for axis in range(3):
                ua, va = _FACE_AXES[axis]
                for side in (0, 1):
                    look = bx.looks[2 * axis + side]
                    put(k, look)
                    # box-local p = R^T (P - c): p[ua] = R[:, ua] · P - R[:, ua] · c
                    A[k, 0] = R[:, ua] / look.texel_m
                    A[k, 1] = R[:, va] / look.texel_m
                    b[k, 0] = (look.offset[0] - R[:, ua] @ c) / look.texel_m
                    b[k, 1] = (look.offset[1] - R[:, va] @ c) / look.texel_m
                    normal[k] = R[:, axis] * (1.0 if side else -1.0)
                    obj[k] = bx.obj
                    k += 1
        return {
            "A": A.astype(np.float32),
            "b": b.astype(np.float32),
            "normal": normal.astype(np.float32),
            "tex": tex,
            "texel": texel.astype(np.float32),
            "gain": gain.astype(np.float32),
            "bias": bias.astype(np.float32),
            "shade": shade.astype(np.float32),
            "obj": obj,
        }

    def face_objects(self) -> np.ndarray:
        """``(F,)`` owning object id of every face (planes: 0)."""
        out = [0] * sum(len(p.looks) for p in self.planes)
        for bx in self.boxes:
            out += [bx.obj] * 6
        return np.asarray(out, np.int64)


# Texture (s, t) axes of a box face whose normal is along `axis`.
_FACE_AXES = {0: (2, 1), 1: (0, 2), 2: (0, 1)}


# --------------------------------------------------------------------------
# Random layouts
# --------------------------------------------------------------------------
def _look(rng: np.random.Generator, bank: TextureBank, group: tuple[str, ...],
          texel: tuple[float, float], normal_w: np.ndarray | None,
          colour: float = 0.25, base: float = 1.0) -> FaceLook:
    """Random appearance from a texture group; shade from the world normal."""
    ids = bank.ids(group)
    tex = int(ids[rng.integers(len(ids))])
    tint = np.exp(rng.normal(0.0, colour, 3))
    tint /= tint.mean()
    gain = base * rng.uniform(0.75, 1.2) * tint
    bias = rng.uniform(-0.06, 0.06, 3) + rng.uniform(-0.05, 0.05)
    shade = 1.0
    if normal_w is not None:
        shade = 0.55 + 0.45 * max(0.0, float(normal_w @ _LIGHT))
    return FaceLook(
        tex=tex,
        texel_m=float(rng.uniform(*texel)),
        offset=(float(rng.uniform(0, 50)), float(rng.uniform(0, 50))),
        gain=gain,
        bias=bias,
        shade=shade,
    )


def _box_looks(rng: np.random.Generator, bank: TextureBank, R_wb: np.ndarray,
               group: tuple[str, ...], texel: tuple[float, float],
               same: bool = False) -> list[FaceLook]:
    looks = []
    first = None
    for axis in range(3):
        for side in (0, 1):
            n = R_wb[:, axis] * (1.0 if side else -1.0)
            lk = _look(rng, bank, group, texel, n)
            if same and first is not None:
                lk = FaceLook(first.tex, first.texel_m, lk.offset, first.gain, first.bias, lk.shade)
            first = first or lk
            looks.append(lk)
    return looks


def _street(rng: np.random.Generator, bank: TextureBank, z0: float, z1: float,
            z_end: float) -> tuple[list[Plane], list[Box], tuple[float, float, float, float], list]:
    """Ground, back walls, end wall and building blocks for z in [z0, z1]."""
    lane_w = float(rng.uniform(2.9, 3.6))
    parking = [bool(rng.random() < 0.7) for _ in range(2)]  # left, right
    x_c = 0.0
    road_half = lane_w + 2.3 * max(parking) + 0.4
    curb_half = road_half + float(rng.uniform(1.8, 4.0))
    back = curb_half + float(rng.uniform(9.0, 16.0))
    up = np.array([0.0, -1.0, 0.0])
    ex, ey, ez = np.eye(3)
    ground = Plane(
        n=ey.copy(), c=0.0, axes=(ex, ez), kind="ground",
        looks=[
            _look(rng, bank, GROUP_ROAD, (0.006, 0.012), up, colour=0.08, base=0.7),
            _look(rng, bank, GROUP_SIDEWALK, (0.004, 0.01), up, colour=0.15),
            _look(rng, bank, GROUP_SIDEWALK, (0.006, 0.015), up, colour=0.3),
        ],
    )
    planes = [ground]
    for sgn in (-1.0, 1.0):
        n = np.array([sgn, 0.0, 0.0])
        planes.append(Plane(n=n, c=sgn * (x_c + sgn * back), axes=(ez, ey), kind="wall",
                            looks=[_look(rng, bank, GROUP_FACADE, (0.02, 0.05), -n)]))
    planes.append(Plane(n=ez.copy(), c=z_end, axes=(ex, ey), kind="end",
                        looks=[_look(rng, bank, GROUP_FACADE, (0.06, 0.14), -ez)]))
    boxes: list[Box] = []
    for sgn in (-1.0, 1.0):
        z = z0 - rng.uniform(0, 10)
        while z < z1:
            length = float(rng.uniform(6.0, 22.0))
            if rng.random() < 0.15:  # a gap between buildings
                z += length * 0.4
                continue
            setback = float(rng.uniform(0.0, 4.0)) if rng.random() < 0.6 else 0.0
            height = float(rng.uniform(5.0, 28.0))
            inner = curb_half + setback
            depth = float(rng.uniform(6.0, max(6.5, back - inner - 0.5)))
            cx = x_c + sgn * (inner + depth / 2)
            cz = z + length / 2
            T = make_T(np.eye(3), np.array([cx, -height / 2, cz]))
            half = np.array([depth / 2, height / 2, length / 2])
            boxes.append(Box(0, T, half, _box_looks(rng, bank, np.eye(3), GROUP_FACADE,
                                                   (0.012, 0.03), same=True)))
            z += length + (float(rng.uniform(0.0, 3.0)) if rng.random() < 0.3 else 0.0)
    road = (x_c, road_half, curb_half, lane_w)
    return planes, boxes, road, parking


def _car_boxes(rng: np.random.Generator, bank: TextureBank, obj: int, R_wo: np.ndarray,
               size: np.ndarray) -> list[Box]:
    """A car as body + cabin boxes in its own frame (z forward, y down, origin on the ground)."""
    w, h, l = size
    clear = 0.22
    body_h = h * 0.55
    body = Box(obj, make_T(np.eye(3), np.array([0.0, -(clear + body_h / 2), 0.0])),
               np.array([w / 2, body_h / 2, l / 2]),
               _box_looks(rng, bank, R_wo, GROUP_OBJECT, (0.004, 0.012)))
    cab_h = h - clear - body_h
    cab_l = l * rng.uniform(0.45, 0.6)
    cab = Box(obj, make_T(np.eye(3), np.array([0.0, -(clear + body_h + cab_h / 2),
                                                 -l * rng.uniform(0.0, 0.12)])),
              np.array([w * 0.45, cab_h / 2, cab_l / 2]),
              _box_looks(rng, bank, R_wo, GROUP_OBJECT, (0.004, 0.012)))
    return [body, cab]


def _car_size(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(1.6, 2.0), rng.uniform(1.35, 1.8), rng.uniform(3.6, 4.9)])


def _footprint_free(p: np.ndarray, r: float, taken: list[tuple[np.ndarray, float]],
                    margin: float = 0.4) -> bool:
    return all(np.hypot(*(p - q)) > r + s + margin for q, s in taken)


def _parked(rng: np.random.Generator, bank: TextureBank, road: tuple, parking: list,
            z0: float, z1: float, objects: list[SceneObject], taken: list) -> list[Box]:
    x_c, road_half, _, lane_w = road
    boxes: list[Box] = []
    for side, sgn in enumerate((-1.0, 1.0)):
        if not parking[side]:
            continue
        z = z0 + rng.uniform(0, 8)
        while z < z1:
            if rng.random() < 0.55:
                size = _car_size(rng)
                x = x_c + sgn * (lane_w + 0.2 + 1.15)
                yaw = rng.normal(0, 0.03) + (np.pi if rng.random() < 0.5 else 0.0)
                R = rot_xyz(0.0, yaw, 0.0)
                T = make_T(R, np.array([x, 0.0, z]))
                r = 0.5 * float(np.hypot(size[0], size[2]))
                p = np.array([x, z])
                if _footprint_free(p, r, taken, margin=0.1):
                    taken.append((p, r))
                    for b in _car_boxes(rng, bank, 0, R, size):
                        b.T_ob = T @ b.T_ob
                        boxes.append(b)
            z += rng.uniform(5.0, 9.0)
    return boxes


#: A moving car must move its centre by at least this many pixels (at KITTI's
#: 375×1242) relative to where it would be if it were static, so "moving" is
#: perceptible in the flow (a sub-pixel mover is label noise for segmentation).
_MIN_MOTION_PX = 3.0


def _image_motion_px(T0: np.ndarray, T1: np.ndarray, T_wc1: np.ndarray) -> float:
    """Pixels (KITTI K) between a car centre moved by its motion and left static, seen at t+1."""
    X = np.array([0.0, -0.8, 0.0, 1.0])
    T_c1w = np.linalg.inv(T_wc1)
    a = T_c1w @ (T0 @ X)  # static hypothesis
    b = T_c1w @ (T1 @ X)  # true position at t+1
    if a[2] < 0.5 or b[2] < 0.5:
        return 0.0
    K = KITTI_K
    pa = K[:2, :2] @ (a[:2] / a[2]) + K[:2, 2]
    pb = K[:2, :2] @ (b[:2] / b[2]) + K[:2, 2]
    return float(np.hypot(*(pa - pb)))


def sample_pair_scene(rng: np.random.Generator, bank: TextureBank) -> tuple[Scene, np.ndarray, np.ndarray]:
    """A street scene for one frame pair.

    Returns ``(scene, T_wc_t, T_wc_t1)``: camera-to-world of the left camera at
    t and t+1. The camera is ~1.65 m above the ground in the right lane; its
    motion moves 0.5–1.5 m forward with a little sideways/vertical drift and
    yaw/pitch/roll of at most 2°. Every pixel sees a surface no further than
    ~78 m (end wall at z ∈ [45, 72] m).
    """
    z_end = float(rng.uniform(45.0, 72.0))
    planes, boxes, road, parking = _street(rng, bank, -12.0, z_end + 5.0, z_end)
    x_c, road_half, curb_half, lane_w = road
    objects: list[SceneObject] = [SceneObject()]

    # Camera at t and its motion (in the frame of camera t).
    cam_x = x_c + lane_w / 2 + float(rng.uniform(-0.5, 0.5))
    height = float(rng.uniform(1.55, 1.75))
    R0 = rot_xyz(np.deg2rad(rng.uniform(-2, 2)), np.deg2rad(rng.uniform(-3, 3)),
                 np.deg2rad(rng.uniform(-1, 1)))
    T_wc0 = make_T(R0, np.array([cam_x, -height, 0.0]))
    fwd = float(rng.uniform(0.5, 1.5))
    t_rel = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.03, 0.03), fwd])
    R_rel = rot_xyz(np.deg2rad(rng.uniform(-1.5, 1.5)), np.deg2rad(rng.uniform(-2, 2)),
                    np.deg2rad(rng.uniform(-1, 1)))
    T_wc1 = T_wc0 @ make_T(R_rel, t_rel)

    # Keep-out zone around the camera path (ground-plane circles).
    taken: list[tuple[np.ndarray, float]] = [
        (np.array([T_wc0[0, 3], T_wc0[2, 3]]), 1.5),
        (np.array([T_wc1[0, 3], T_wc1[2, 3]]), 1.5),
        (np.array([cam_x, (T_wc0[2, 3] + T_wc1[2, 3]) / 2]), 1.5),
    ]
    boxes += _parked(rng, bank, road, parking, -8.0, z_end - 4.0, objects, taken)

    # 0–4 moving cars, rigid motion D in their own frame.
    n_moving = int(rng.choice(5, p=[0.1, 0.2, 0.25, 0.25, 0.2]))
    tries = 0
    while len(objects) - 1 < n_moving and tries < 100:
        tries += 1
        size = _car_size(rng)
        r = 0.5 * float(np.hypot(size[0], size[2]))
        lane = rng.choice([-1.0, 1.0])
        x = x_c + lane * lane_w / 2 + rng.uniform(-0.6, 0.6)
        z = float(rng.uniform(6.0, min(40.0, z_end - 8.0)))
        if rng.random() < 0.15:  # crossing the street
            yaw = np.pi / 2 * rng.choice([-1, 1]) + rng.normal(0, 0.15)
            x = x_c + rng.uniform(-road_half + 1.5, road_half - 1.5)
        else:
            yaw = (0.0 if lane > 0 else np.pi) + rng.normal(0, 0.12)
        speed = float(rng.uniform(0.5, 1.5)) * (1.0 if rng.random() < 0.8 else -1.0)
        dyaw = float(np.deg2rad(rng.uniform(-4, 4)))
        D = make_T(rot_xyz(0.0, dyaw, 0.0),
                   np.array([rng.uniform(-0.1, 0.1), 0.0, speed]))
        R = rot_xyz(0.0, yaw, 0.0)
        T0 = make_T(R, np.array([x, 0.0, z]))
        T1 = T0 @ D
        p0 = np.array([T0[0, 3], T0[2, 3]])
        p1 = np.array([T1[0, 3], T1[2, 3]])
        if abs(p0[0] - x_c) > road_half - 0.8 or abs(p1[0] - x_c) > road_half - 0.8:
            continue
        if _image_motion_px(T0, T1, T_wc1) < _MIN_MOTION_PX:
            continue
        if not (_footprint_free(p0, r, taken) and _footprint_free(p1, r, taken)
                and _footprint_free((p0 + p1) / 2, r, taken)):
            continue
        taken += [(p0, r), (p1, r), ((p0 + p1) / 2, r)]
        objects.append(SceneObject(T0, D))
        boxes += _car_boxes(rng, bank, len(objects) - 1, R, size)
    return Scene(planes, boxes, objects, road), T_wc0, T_wc1


def sample_odometry_scene(rng: np.random.Generator, bank: TextureBank,
                          frames: int) -> tuple[Scene, np.ndarray]:
    """A long static street with traffic, and a smooth camera trajectory.

    Returns ``(scene, T_wc)`` with ``T_wc (frames, 4, 4)`` camera-to-world of
    the left camera at each frame. Moving cars keep to their own lane (one car
    per lane and direction band) and never meet the camera.
    """
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    speed = 1.0 + 0.35 * np.sin(np.linspace(0, rng.uniform(2, 6), frames) + rng.uniform(0, 6))
    speed *= rng.uniform(0.8, 1.1)
    z_cam = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    length = float(z_cam[-1])
    z_end = length + float(rng.uniform(55.0, 70.0))
    planes, boxes, road, parking = _street(rng, bank, -12.0, z_end + 5.0, z_end)
    x_c, road_half, curb_half, lane_w = road
    objects: list[SceneObject] = [SceneObject()]
    height = float(rng.uniform(1.55, 1.75))
    period = rng.uniform(60, 140)
    ph = rng.uniform(0, 2 * np.pi)
    x_cam = x_c + lane_w / 2 + 0.35 * np.sin(2 * np.pi * z_cam / period + ph)
    dxdz = 0.35 * 2 * np.pi / period * np.cos(2 * np.pi * z_cam / period + ph)
    k = np.arange(frames)
    yaw = np.arctan(dxdz) + np.deg2rad(0.5) * np.sin(k / 7.0 + ph)
    pitch = np.deg2rad(0.8) * np.sin(k / 5.0 + 2 * ph)
    roll = np.deg2rad(0.5) * np.sin(k / 9.0 + 3 * ph)
    T_wc = np.stack([make_T(rot_xyz(pitch[i], yaw[i], roll[i]),
                            np.array([x_cam[i], -height, z_cam[i]])) for i in range(frames)])
    taken = [(np.array([x_cam[i], z_cam[i]]), 1.5) for i in range(0, frames, 2)]
    boxes += _parked(rng, bank, road, parking, -8.0, z_end - 4.0, objects, taken)
    # Oncoming traffic in the left lane; faster traffic ahead in the camera's lane.
    # Oncoming cars share one speed, so they keep their spacing and never meet.
    v_on = float(rng.uniform(0.6, 1.5))
    z = float(rng.uniform(10.0, 30.0))
    for _ in range(int(rng.integers(1, 4))):
        if z > z_end - 5.0:
            break
        size = _car_size(rng)
        T0 = make_T(rot_xyz(0.0, np.pi, 0.0), np.array([x_c - lane_w / 2, 0.0, z]))
        objects.append(SceneObject(T0, make_T(np.eye(3), np.array([0.0, 0.0, v_on]))))
        boxes += _car_boxes(rng, bank, len(objects) - 1, T0[:3, :3], size)
        z += float(rng.uniform(12.0, 40.0))
    if rng.random() < 0.7:
        size = _car_size(rng)
        v = float(speed.max() + rng.uniform(0.2, 0.6))
        T0 = make_T(np.eye(3), np.array([x_c + lane_w / 2, 0.0, float(rng.uniform(9.0, 20.0))]))
        objects.append(SceneObject(T0, make_T(np.eye(3), np.array([0.0, 0.0, v]))))
        boxes += _car_boxes(rng, bank, len(objects) - 1, np.eye(3), size)
    return Scene(planes, boxes, objects, road), T_wc
