"""A TaxiNet-style runway image generator: the view of a wing-mounted camera of an aircraft taxiing.

Geometry (all lengths in meters, angles in degrees):

* the runway is the strip ``0 <= X <= length``, ``|Y| <= width / 2`` of the ground plane ``Z = 0``; ``X``
  points down the runway, ``Y`` to the left of it;
* the camera is a pinhole at height ``height`` above the ground, at downtrack position ``s`` and
  **cross-track error** ``d`` (``d > 0``: right of the centerline, so the camera sits at ``Y = -d``), with
  **heading error** ``theta`` (``theta > 0``: nose turned left, counter-clockwise seen from above), pitched
  down by ``pitch`` and with no roll;
* a pixel ``(u, v)`` (``u`` to the right, ``v`` down, the principal point at the image center) looks along
  ``(F, L, -Z) ~ (f cos p - (v - cy) sin p, u - cx, f sin p + (v - cy) cos p)`` in the heading-aligned frame
  (forward ``F``, right ``L``); where that ray goes down it meets the ground at forward distance
  ``F = h (f cos p - (v - cy) sin p) / (f sin p + (v - cy) cos p)`` and ``L = h (u - cx) / (...)``.
  These depend on the pixel only, so they are computed once; a pose just rotates and shifts them:
  ``X = s + F cos(theta) + L sin(theta)``, ``Y = -d + F sin(theta) - L cos(theta)``.

Consequences a test can check: the horizon is the row ``v = cy - f tan(pitch)``; the centerline's vanishing
point is at ``u = cx + f tan(theta) / cos(pitch)`` on it, independent of ``d``; at a near row the centerline is at
``L = -d`` when ``theta = 0``, i.e. left of the image center when the aircraft is right of the line.

Appearance: asphalt with a procedural texture and skid marks, a dashed white centerline (FAA: 36 m stripes,
24 m gaps, 0.9 m wide), solid edge lines, grass or dirt beyond with its own texture, distance haze, a sky
gradient; conditions ``morning``, ``afternoon``, ``overcast`` and ``night`` as lighting (night: ambient
light plus the aircraft's landing light falling off with distance); sensor noise, blur and an optional
fixed occluder (the wheel and strut of the aircraft at the lower right, as in the TaxiNet images).

Labels follow TaxiNet's ``labels.csv``: ``d`` (normalized ``d / 10``), ``theta`` (normalized
``theta / 30``), ``s`` (normalized ``s / 2982``, the length of the TaxiNet runway), ``period_of_day``
(0 morning, 1 afternoon, 2 night) and ``cloud_type`` (0 clear, 4 overcast, X-Plane's codes).

Everything is NumPy, vectorized over a batch, and deterministic given a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "CONDITIONS",
    "LABEL_BOX",
    "Camera",
    "Poses",
    "RunwayRenderer",
    "RunwayStyle",
    "rmse_m_deg",
]

Array = NDArray[np.float32]
Condition = Literal["morning", "afternoon", "overcast", "night"]
CONDITIONS: tuple[Condition, ...] = ("morning", "afternoon", "overcast", "night")

#: TaxiNet's codes for the condition columns of labels.csv.
PERIOD_OF_DAY = {"morning": 0, "afternoon": 1, "overcast": 1, "night": 2}
CLOUD_TYPE = {"morning": 0, "afternoon": 0, "overcast": 4, "night": 0}

D_NORM = 10.0  # meters
THETA_NORM = 30.0  # degrees
RUNWAY_LENGTH = 2982.0  # meters, the TaxiNet runway (normalizes the downtrack position)
D_MAX = 10.0  # meters: the largest cross-track error a pose is generated with
THETA_MAX = 25.0  # degrees: the largest heading error
#: The box the normalized labels ``(d / 10, theta / 30)`` live in; served answers are clipped to it.
LABEL_BOX = (np.array([-D_MAX / D_NORM, -THETA_MAX / THETA_NORM]), np.array([D_MAX / D_NORM, THETA_MAX / THETA_NORM]))


def rmse_m_deg(y: NDArray[np.floating], y_true: NDArray[np.floating]) -> tuple[float, float]:
    """Cross-track (m) and heading (deg) RMSE of normalized answers ``(d / D_NORM, theta / THETA_NORM)``,
    ``(n, 2)`` each: the unit every report of the perception task gives."""
    err = np.asarray(y, dtype=np.float64) - np.asarray(y_true, dtype=np.float64)
    rmse = np.sqrt(np.mean(np.square(err), axis=0)) * (D_NORM, THETA_NORM)
    return float(rmse[0]), float(rmse[1])


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: image size, horizontal field of view, height above ground and downward pitch."""

    width: int = 360
    height_px: int = 200
    hfov_deg: float = 60.0
    height_m: float = 2.5
    pitch_deg: float = 10.0

    def __post_init__(self) -> None:
        if self.width < 8 or self.height_px < 8:
            raise ValueError("image must be at least 8x8 pixels")
        if not 10 <= self.hfov_deg <= 150:
            raise ValueError("hfov_deg must lie in [10, 150]")
        if self.height_m <= 0:
            raise ValueError("height_m must be > 0")
        if not 0 < self.pitch_deg < 60:
            raise ValueError("pitch_deg must lie in (0, 60)")

    @property
    def focal_px(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2

    @property
    def cy(self) -> float:
        return (self.height_px - 1) / 2

    @property
    def horizon_row(self) -> float:
        return self.cy - self.focal_px * math.tan(math.radians(self.pitch_deg))

    def vanishing_column(self, theta_deg: float) -> float:
        """Image column of the runway's vanishing point for heading error ``theta``."""
        return self.cx + self.focal_px * math.tan(math.radians(theta_deg)) / math.cos(math.radians(self.pitch_deg))

    def project(self, d: float, theta_deg: float, s: float, X: float, Y: float) -> tuple[float, float] | None:
        """Pixel ``(u, v)`` of ground point ``(X, Y)`` seen from pose ``(d, theta, s)``; ``None`` if behind."""
        th = math.radians(theta_deg)
        dx, dy = X - s, Y + d
        F = dx * math.cos(th) + dy * math.sin(th)
        L = dx * math.sin(th) - dy * math.cos(th)
        p = math.radians(self.pitch_deg)
        f = self.focal_px
        # camera frame: z along the optical axis, y down
        zc = F * math.cos(p) + self.height_m * math.sin(p)
        yc = -F * math.sin(p) + self.height_m * math.cos(p)
        if zc <= 1e-6:
            return None
        return self.cx + f * L / zc, self.cy + f * yc / zc


@dataclass(frozen=True)
class RunwayStyle:
    """The fixed world: runway size and markings."""

    runway_width: float = 30.0
    runway_length: float = RUNWAY_LENGTH
    centerline_width: float = 0.9
    stripe_length: float = 36.0
    stripe_gap: float = 24.0
    edge_line_width: float = 0.9
    texture_seed: int = 7


@dataclass(frozen=True)
class Poses:
    """A batch of poses and conditions: the labels of the images rendered from them."""

    d: NDArray[np.float64]
    theta: NDArray[np.float64]
    s: NDArray[np.float64]
    condition: NDArray[np.str_]
    occluder: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    #: X-Plane's cloud type per image (0 clear .. 4 overcast); by default the condition's (``CLOUD_TYPE``)
    cloud: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        n = self.d.shape[0]
        if not (self.theta.shape == self.s.shape == self.condition.shape == (n,)):
            raise ValueError("d, theta, s and condition must be 1-D arrays of one length")
        if self.occluder.shape != (n,):
            object.__setattr__(self, "occluder", np.zeros(n, dtype=bool))
        bad = set(np.unique(self.condition).tolist()) - set(CONDITIONS)
        if bad:
            raise ValueError(f"unknown condition(s) {sorted(bad)}; known: {', '.join(CONDITIONS)}")
        if self.cloud.shape != (n,):
            object.__setattr__(self, "cloud", np.array([CLOUD_TYPE[str(c)] for c in self.condition], dtype=np.int64))
        elif n and not ((self.cloud >= 0) & (self.cloud <= 4)).all():
            raise ValueError("cloud types lie in 0..4 (clear, cirrus, scattered, broken, overcast)")

    def __len__(self) -> int:
        return int(self.d.shape[0])

    def __getitem__(self, idx: slice | NDArray[np.int64]) -> Poses:
        return Poses(self.d[idx], self.theta[idx], self.s[idx], self.condition[idx], self.occluder[idx],
                     self.cloud[idx])

    @property
    def targets(self) -> NDArray[np.float32]:
        """The regression targets: ``(d / 10, theta / 30)`` per image."""
        return np.stack([self.d / D_NORM, self.theta / THETA_NORM], axis=1).astype(np.float32)


def _value_noise(rng: np.random.Generator, size: int, octaves: int) -> Array:
    """A tileable multi-octave value-noise texture in [-1, 1], built by upsampling random grids."""
    out = np.zeros((size, size), dtype=np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 4 * 2**o
        grid = rng.standard_normal((cells, cells)).astype(np.float32)
        # bilinear, periodic upsampling of the grid to the texture size
        t = np.arange(size, dtype=np.float32) * cells / size
        i0 = np.floor(t).astype(int)
        w = (t - i0)[:, None]
        i1 = (i0 + 1) % cells
        rows = grid[i0] * (1 - w) + grid[i1] * w
        wc = (t - i0)[None, :]
        out += amp * (rows[:, i0] * (1 - wc) + rows[:, i1] * wc)
        total += amp
        amp *= 0.55
    out /= total
    return np.clip(out / (3 * out.std() + 1e-6), -1, 1)


class RunwayRenderer:
    """Render batches of runway images from poses (scene ``taxinet-v1``: this module's own look, with ``d > 0``
    right of the centerline; :class:`perception.xplane.XPlaneRenderer` is the scene that imitates X-Plane).

    Example::

        >>> r = RunwayRenderer()
        >>> poses = r.sample_poses(np.random.default_rng(0), 4, s_range=(0, 1000))
        >>> images = r.render(poses, np.random.default_rng(1))
        >>> images.shape, images.dtype
        ((4, 200, 360, 3), dtype('uint8'))
    """

    scene = "taxinet-v1"
    #: The sign of ``d`` in the kinematics ``d' = D_SIGN * speed * sin(theta)``: here ``d > 0`` is right of
    #: the line, so a nose turned left (``theta > 0``) makes it shrink.
    D_SIGN = -1.0

    def __init__(self, camera: Camera | None = None, style: RunwayStyle | None = None) -> None:
        self.camera = camera or Camera()
        self.style = style or RunwayStyle()
        c = self.camera
        f, p = c.focal_px, math.radians(c.pitch_deg)
        v = np.arange(c.height_px, dtype=np.float64)[:, None] - c.cy
        u = np.arange(c.width, dtype=np.float64)[None, :] - c.cx
        down = f * math.sin(p) + v * math.cos(p)  # > 0 where the ray goes below the horizon
        self._ground = np.broadcast_to(down > 1e-3, (c.height_px, c.width))
        safe = np.where(down > 1e-3, down, 1.0)
        self._F = np.broadcast_to(c.height_m * (f * math.cos(p) - v * math.sin(p)) / safe,
                                  (c.height_px, c.width)).astype(np.float32)
        self._L = (c.height_m * u / safe).astype(np.float32)
        # ray elevation above the horizon, for the sky gradient
        self._elev = np.broadcast_to(-down / np.hypot(f, v), (c.height_px, c.width)).astype(np.float32)
        # the footprint of a pixel on the ground grows with distance: texture contrast fades with it
        self._tex_fade = np.exp(-self._F / 60.0).astype(np.float32)
        self._haze = (1.0 - np.exp(-self._F / 900.0)).astype(np.float32)
        rng = np.random.default_rng(self.style.texture_seed)
        self._asphalt = _value_noise(rng, 256, 5)
        self._skid1d = np.clip(_value_noise(rng, 256, 3)[0], 0, 1)
        self._occluder_mask = self._make_occluder()
        # sensor noise is read at a random offset from a bank of normals: drawing fresh ones per pixel
        # would cost more than the rest of the rendering
        self._noise_bank = rng.standard_normal(4 * c.height_px * c.width * 3, dtype=np.float32)

    # -- poses -------------------------------------------------------------------------------------

    def sample_poses(
        self,
        rng: np.random.Generator,
        n: int,
        *,
        s_range: tuple[float, float] = (0.0, RUNWAY_LENGTH - 600.0),
        d_max: float = D_MAX,
        theta_max: float = THETA_MAX,
        conditions: tuple[Condition, ...] = CONDITIONS,
        occluder_share: float = 0.5,
    ) -> Poses:
        """``n`` independent poses: ``d`` and ``theta`` uniform, ``s`` uniform in ``s_range``."""
        if n < 0:
            raise ValueError("n must be >= 0")
        cond = np.asarray(conditions)[rng.integers(0, len(conditions), size=n)]
        return Poses(
            d=rng.uniform(-d_max, d_max, n),
            theta=rng.uniform(-theta_max, theta_max, n),
            s=rng.uniform(*s_range, n),
            condition=cond,
            occluder=rng.random(n) < occluder_share,
        )

    def trajectory(
        self,
        rng: np.random.Generator,
        n: int,
        *,
        fps: float = 10.0,
        speed: float = 5.0,
        s0: float = 100.0,
        condition: Condition = "afternoon",
        occluder: bool = True,
        d_max: float = D_MAX,
        theta_max: float = THETA_MAX,
    ) -> tuple[Poses, NDArray[np.float64]]:
        """A taxiing run: ``n`` frames at ``fps`` with smoothly varying ``d``, ``theta`` and ``s``.

        The aircraft rolls at ``speed`` m/s; its heading error follows a smoothed random walk pulled back
        towards the centerline by a proportional steering law (so it weaves, as a TaxiNet run does), and
        ``d`` integrates the kinematics ``d' = D_SIGN * speed * sin(theta)``. Returns the poses and the frame
        times in seconds.
        """
        if n < 1 or fps <= 0 or speed < 0:
            raise ValueError("n >= 1, fps > 0 and speed >= 0 are required")
        dt = 1.0 / fps
        d = np.empty(n)
        th = np.empty(n)
        d[0], th[0] = rng.uniform(-0.5, 0.5) * d_max, rng.uniform(-0.3, 0.3) * theta_max
        rate = 0.0
        for k in range(1, n):
            # heading rate: smoothed noise plus a pull towards the heading that steers back to the line
            target = np.clip(-self.D_SIGN * 0.9 * d[k - 1], -theta_max, theta_max)  # deg per m of error
            rate = 0.9 * rate + 0.1 * (rng.normal(0.0, 12.0) + 0.6 * (target - th[k - 1]))
            th[k] = np.clip(th[k - 1] + rate * dt, -theta_max, theta_max)
            d[k] = np.clip(d[k - 1] + self.D_SIGN * speed * math.sin(math.radians(th[k])) * dt, -d_max, d_max)
        s = s0 + speed * dt * np.arange(n, dtype=np.float64)
        if s[-1] > self.style.runway_length:
            raise ValueError(f"the run leaves the runway ({s[-1]:.0f} m > {self.style.runway_length:.0f} m)")
        poses = Poses(d, th, s, np.full(n, condition), np.full(n, occluder))
        return poses, dt * np.arange(n, dtype=np.float64)

    # -- rendering ---------------------------------------------------------------------------------

    def _make_occluder(self) -> NDArray[np.bool_]:
        c = self.camera
        v = np.arange(c.height_px)[:, None] / c.height_px
        u = np.arange(c.width)[None, :] / c.width
        wheel = ((u - 0.86) / 0.11) ** 2 + ((v - 1.0) / 0.22) ** 2 < 1.0
        strut = (np.abs(u - (0.93 - 0.25 * (1 - v))) < 0.025) & (v > 0.55)
        return wheel | strut

    def _layers(self, condition: str) -> tuple[Array, Array, Array]:
        """Per-condition layers, cached: ``rgb = base * mult + add`` composes light, haze and sky.

        ``mult`` carries the light's colour, the landing light at night and ``1 - haze`` on the ground (0 on
        the sky); ``add`` carries the haze colour on the ground and the sky gradient above the horizon;
        ``occ`` is the occluder's colour. All are scaled to 0..255.
        """
        cache = self.__dict__.setdefault("_layer_cache", {})
        if condition not in cache:
            ground = self._ground[..., None]
            light = np.asarray(self._light(condition), dtype=np.float32)
            haze_rgb = np.asarray(self._haze_colour(condition), dtype=np.float32)
            haze = self._haze[..., None]
            mult = light * (1 - haze)
            if condition == "night":
                F, L = self._F, self._L
                beam = np.exp(-F / 45.0) * np.exp(-np.square(L / np.maximum(F, 1.0) / 0.6))
                mult = mult * (0.12 + 1.1 * beam)[..., None]
            e = np.clip(self._elev / 0.35, 0, 1)[..., None]
            sky = haze_rgb * (1 - e) + np.asarray(self._sky_top(condition), dtype=np.float32) * e
            add = np.where(ground, haze_rgb * haze, sky)
            mult = np.where(ground, mult, 0.0)
            shade = 0.10 + 0.08 * (np.arange(self.camera.width) / self.camera.width)[None, :, None]
            occ = np.broadcast_to(shade * light, add.shape)
            cache[condition] = tuple(np.ascontiguousarray(a * 255, dtype=np.float32) for a in (mult, add, occ))
        return cache[condition]

    def render(self, poses: Poses, rng: np.random.Generator, *, noise: bool = True) -> NDArray[np.uint8]:
        """Images of shape ``(n, H, W, 3)``, ``uint8`` RGB, one per pose.

        Per-image appearance (asphalt tone, grass or dirt, texture contrast, blur, sensor noise) is drawn
        from ``rng``; with ``noise=False`` the blur and sensor noise are left out.
        """
        n = len(poses)
        c = self.camera
        out = np.empty((n, c.height_px, c.width, 3), dtype=np.uint8)
        for i in range(n):
            out[i] = self._render_one(poses, i, rng, noise)
        return out

    def _render_one(self, poses: Poses, i: int, rng: np.random.Generator, noise: bool) -> NDArray[np.uint8]:
        st = self.style
        th = math.radians(float(poses.theta[i]))
        cos, sin = np.float32(math.cos(th)), np.float32(math.sin(th))
        F, L = self._F, self._L
        X = F * cos + L * sin
        X += np.float32(poses.s[i])
        Y = F * sin - L * cos
        Y -= np.float32(poses.d[i])
        absY = np.abs(Y)
        half = st.runway_width / 2
        on_runway = (absY <= half) & (X >= 0) & (X <= st.runway_length)

        # per-image appearance
        tone = np.float32(rng.uniform(0.30, 0.45))
        tex_amp = np.float32(rng.uniform(0.04, 0.10))
        ground_rgb = (np.array([0.45, 0.38, 0.28]) if rng.random() < 0.3 else np.array([0.30, 0.42, 0.20]))
        ground_rgb = (ground_rgb * rng.uniform(0.85, 1.15)).astype(np.float32)

        # one texture lookup serves asphalt and grass (a 256x256 tile, 1/3 m per texel)
        ti = (X * 3).astype(np.int32)
        ti &= 255
        tj = (Y * 3).astype(np.int32)
        tj &= 255
        ti <<= 8
        ti |= tj
        tex = self._asphalt.ravel()[ti]
        tex *= self._tex_fade
        # skid marks: dark streaks about 3 m either side of the centerline, patchy along the runway
        si = (X * 0.35).astype(np.int32)
        si &= 255
        skid = self._skid1d[si]
        band = absY - 3.0
        band *= band
        band *= np.float32(-1 / 1.5)
        band += 1.0
        np.maximum(band, 0.0, out=band)
        band *= skid
        lum = tex * tex_amp
        lum += tone
        band *= np.float32(-0.45)
        band += 1.0
        lum *= band
        phase = np.mod(X, np.float32(st.stripe_length + st.stripe_gap))
        paint = (absY <= st.centerline_width / 2) & (phase < st.stripe_length)
        paint |= absY >= half - st.edge_line_width
        paint &= on_runway
        lum[paint] = 0.85
        grass = tex * np.float32(0.25)
        grass += 1.0
        base = np.where(on_runway, lum, grass)

        mult, add, occ = self._layers(str(poses.condition[i]))
        # tint: grey on the runway, the ground's colour beyond it
        tint = np.where(on_runway[..., None], np.float32(1.0), ground_rgb)
        rgb = tint * mult
        rgb *= base[..., None]
        rgb += add
        if poses.occluder[i]:
            m = self._occluder_mask
            rgb[m] = occ[m]
        if noise:
            a = np.float32(0.25 * min(1.0, rng.uniform(0.0, 1.2)))  # 3-tap blur weight, up to sigma ~ 0.7 px
            if a > 0.01:
                rgb[1:-1] = (1 - 2 * a) * rgb[1:-1] + a * (rgb[:-2] + rgb[2:])
                rgb[:, 1:-1] = (1 - 2 * a) * rgb[:, 1:-1] + a * (rgb[:, :-2] + rgb[:, 2:])
            sigma = (9.0 if poses.condition[i] == "night" else 4.0) * rng.uniform(0.5, 1.5)
            bank = self._noise_bank
            k = int(rng.integers(0, bank.size - rgb.size))
            rgb += np.float32(sigma) * bank[k:k + rgb.size].reshape(rgb.shape)
        np.clip(rgb, 0, 255, out=rgb)
        return rgb.astype(np.uint8)

    @staticmethod
    def _light(condition: str) -> tuple[float, float, float]:
        return {
            "morning": (1.10, 0.98, 0.82),
            "afternoon": (1.20, 1.18, 1.12),
            "overcast": (0.85, 0.87, 0.90),
            "night": (0.55, 0.55, 0.70),
        }[condition]

    @staticmethod
    def _sky_top(condition: str) -> tuple[float, float, float]:
        return {"morning": (0.45, 0.60, 0.85), "afternoon": (0.30, 0.52, 0.90),
                "overcast": (0.62, 0.64, 0.67), "night": (0.01, 0.01, 0.04)}[condition]

    @staticmethod
    def _haze_colour(condition: str) -> tuple[float, float, float]:
        return {
            "morning": (0.85, 0.78, 0.70),
            "afternoon": (0.78, 0.84, 0.92),
            "overcast": (0.70, 0.72, 0.74),
            "night": (0.04, 0.05, 0.09),
        }[condition]
