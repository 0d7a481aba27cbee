"""A runway renderer that imitates the NASA ULI X-Plane TaxiNet frames (scene ``xplane``).

**Where each fact comes from.** The NASA ULI X-Plane simulator's own files: its X-Camera file
(``data/X-Camera_Car_C208B.csv``, camera "TaxiNet") puts the camera on the right wing of a Cessna 208B,
2.17 m right of the aircraft's reference point, turned 5 degrees right and 5 down, with an 80 degree field of
view; its data recorder grabs a 1720x960 region of the screen and files it as
``MWH_Runway04_{morning,afternoon,night}_{clear,cirrus,scattered,broken,overcast}_{episode}_{step}.png``;
its ``xpc3_helper`` defines the labels: the cross-track error is the home frame's x, **positive to the
left** of the runway's direction, and the heading error is ``53.7 - psi``, **positive with the nose to the
left**; downtrack 0 to 2982 m. Measured from the real frames (geometry common to every frame, not fitted to
any one): the runway's vanishing point moves by ``f tan(theta - 5 deg)`` with ``f`` about 0.68 of the image
width (72 degrees across the captured width: the capture is a crop of the 80-degree view), the horizon sits
at a quarter of the image height, and the slope of the runway's edge line against its lateral distance gives
a camera about 2 m above the ground. The white engine cowling of the Caravan's nose fills the left edge
with the nose gear below it. MWH runway 04 is 100 ft (30.5 m) wide with FAA precision markings: threshold
bars, the designation, touchdown-zone and aiming-point bars, a dashed centerline (36.6 m stripes, 24.4 m
gaps), edge stripes, and heavy rubber deposits in the touchdown zones of both directions.

**Domain randomization**, per image, where an exact match is not possible: the camera's focal length,
pitch, roll, height, mounting yaw and offset; asphalt tone, texture and wear; rubber deposits; paint
brightness; terrain colour; sky colours, clouds by X-Plane's cloud types (0 clear, 1 cirrus, 2 scattered,
3 broken, 4 overcast), haze and fog; the time of day (morning, afternoon, night: near darkness, runway edge
and centerline lights, threshold and end lights, the aircraft's taxi light); exposure, white balance,
gamma, vignetting, blur, sensor noise and JPEG compression. With ``weather=True`` (scene ``xplane-v2``),
also the weather X-Plane renders: the aircraft's own shadow under a low afternoon sun, cloud shadows, rain
under an overcast (:class:`_Weather`).

Poses, splits and labels are :mod:`perception.runway`'s, with TaxiNet's sign of ``d``: this renderer puts
the aircraft at ``Y = +d`` (``Y`` to the left of the runway).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.runway import RUNWAY_LENGTH, Poses, RunwayRenderer, RunwayStyle, _value_noise

__all__ = ["MWH04", "XPlaneCamera", "XPlaneRenderer"]

Array = NDArray[np.float32]

#: X-Plane's cloud types, as in the dataset's ``cloud_type`` column.
CLOUD_NAMES = ("clear", "cirrus", "scattered", "broken", "overcast")


@dataclass(frozen=True)
class XPlaneCamera:
    """The TaxiNet camera as the frames show it (module docstring), and how far each image may stray."""

    width: int = 360
    height_px: int = 200
    focal_frac: float = 0.684  # focal length / image width: 72 degrees across the frame
    horizon_frac: float = 0.25  # the horizon's row / image height, level aircraft
    height_m: float = 2.0
    mount_right_m: float = 2.17  # the X-Camera offset, right of the aircraft's reference point
    mount_yaw_deg: float = 5.0  # turned right
    # per-image jitter (uniform half-widths): a sensor and mount that vary a little between users
    focal_jitter: float = 0.06
    horizon_jitter: float = 0.025
    height_jitter_m: float = 0.25
    yaw_jitter_deg: float = 1.5
    roll_jitter_deg: float = 1.0
    mount_jitter_m: float = 0.3

    @property
    def focal_px(self) -> float:
        return self.focal_frac * self.width

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 / self.focal_frac))


#: MWH runway 04: 30.5 m wide, 2982 m long, FAA precision markings (module docstring). The centerline's
#: width is drawn per image, so ``centerline_width`` is not used.
MWH04 = RunwayStyle(runway_width=30.48, runway_length=RUNWAY_LENGTH, stripe_length=36.6, stripe_gap=24.4,
                    edge_line_width=0.91, texture_seed=11)


def _segments_mask(X: NDArray[np.floating[Any]], Y: NDArray[np.floating[Any]],
                   boxes: list[tuple[float, float, float, float]]) -> NDArray[np.bool_]:
    """Points inside any of the axis-aligned boxes ``(x0, x1, y0, y1)`` of the ground plane."""
    m = np.zeros(X.shape, dtype=bool)
    for x0, x1, y0, y1 in boxes:
        m |= (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    return m


#: Strokes of the runway designation digits on a 3 x 5 grid (column, row of each lit cell, row 0 at the
#: far end of the digit as the pilot reads it).
_DIGITS = {
    "2": ["###", "..#", "###", "#..", "###"],
    "4": ["#.#", "#.#", "###", "..#", "..#"],
}


def _markings(length: float, half: float) -> list[tuple[float, float, float, float]]:
    """Boxes of the threshold bars, designations, aiming-point and touchdown-zone bars at both ends."""
    near: list[tuple[float, float, float, float]] = []
    for k in range(4):  # threshold: 8 bars of 1.75 m, 45.7 m long, from 6 m past the threshold
        y0 = 1.75 + 3.5 * k
        near += [(6.0, 51.7, y0, y0 + 1.75), (6.0, 51.7, -y0 - 1.75, -y0)]
    for x, count in ((152.0, 3), (457.0, 2), (610.0, 2), (762.0, 1), (914.0, 1)):  # touchdown zone
        for j in range(count):
            y0 = 5.0 + 2.8 * j
            near += [(x, x + 22.9, y0, y0 + 1.8), (x, x + 22.9, -y0 - 1.8, -y0)]
    near += [(305.0, 350.7, 5.5, 11.5), (305.0, 350.7, -11.5, -5.5)]  # aiming point
    boxes = list(near)
    # the designation: "4" at this end, "22" at the far end (read from the other direction)
    cell_x, cell_y = 3.7, 1.6  # an 18.3 m tall, 4.8 m wide digit
    for text, x0, flip in (("4", 60.0, False), ("22", length - 60.0, True)):
        width = len(text) * 3 * cell_y + (len(text) - 1) * cell_y
        for n, ch in enumerate(text):
            for row, line in enumerate(_DIGITS[ch]):
                for col, c in enumerate(line):
                    if c != "#":
                        continue
                    if not flip:  # rows go down the runway; columns from left (+Y) to right
                        xa = x0 + (4 - row) * cell_x
                        yl = width / 2 - (n * 4 + col) * cell_y
                    else:
                        xa = x0 - (5 - row) * cell_x
                        yl = -width / 2 + (n * 4 + col + 1) * cell_y
                    boxes.append((xa, xa + cell_x, yl - cell_y, yl))
    for x0, x1, y0, y1 in near:  # the far end's bars, mirrored
        boxes.append((length - x1, length - x0, -y1, -y0))
    return boxes


class XPlaneRenderer(RunwayRenderer):
    """Render runway frames that look like the NASA ULI X-Plane TaxiNet frames (module docstring).

    >>> r = XPlaneRenderer()
    >>> poses = r.sample_poses(np.random.default_rng(0), 2, s_range=(0, 1000))
    >>> r.render(poses, np.random.default_rng(1)).shape
    (2, 200, 360, 3)
    """

    scene = "xplane"
    #: TaxiNet's sign: ``d > 0`` is left of the centerline, so a nose turned left (``theta > 0``) makes it grow.
    D_SIGN = 1.0

    def __init__(self, camera: XPlaneCamera | None = None, style: RunwayStyle | None = None, *,
                 randomize: bool = True, weather: bool = False) -> None:
        self.xcam = camera or XPlaneCamera()
        #: scene ``xplane-v2``: shadows by day, rain under an overcast (:class:`_Weather`)
        self.weather = weather
        if weather:
            self.scene = "xplane-v2"
        self.style = style or MWH04
        # the base class's name, for what every renderer offers (the image size)
        self.camera = self.xcam  # type: ignore[assignment]
        self.randomize = randomize
        c = self.xcam
        self._u = np.broadcast_to((np.arange(c.width, dtype=np.float32) - (c.width - 1) / 2)[None, :],
                                  (c.height_px, c.width))
        self._v = np.broadcast_to((np.arange(c.height_px, dtype=np.float32) - (c.height_px - 1) / 2)[:, None],
                                  (c.height_px, c.width))
        st = self.style
        rng = np.random.default_rng(st.texture_seed)
        self._tex = _value_noise(rng, 512, 7)  # fine asphalt and terrain grain
        self._patch = _value_noise(rng, 256, 3)  # patches: terrain colour, wear, rubber density
        self._tracks = _tracks(rng, 1024)  # tire tracks across the runway, about 16 texels per meter
        self._boxes = _markings(st.runway_length, st.runway_width / 2)
        self._noise_bank = rng.standard_normal(4 * c.height_px * c.width * 3, dtype=np.float32)
        self._nose, self._nose_shade, self._gear = self._aircraft()
        self._lights = self._light_positions()

    def sample_poses(self, rng: np.random.Generator, n: int, **kw: Any) -> Poses:
        """As :meth:`RunwayRenderer.sample_poses`, with X-Plane's cloud types drawn per image: overcast is
        type 4; by day the others are clear, cirrus, scattered or broken; at night any."""
        p = super().sample_poses(rng, n, **kw)
        day = rng.choice(4, size=n, p=[0.4, 0.2, 0.2, 0.2])
        cloud = np.where(p.condition == "overcast", 4, np.where(p.condition == "night", rng.integers(0, 5, n), day))
        return Poses(p.d, p.theta, p.s, p.condition, p.occluder, cloud.astype(np.int64))

    # -- the fixed parts ----------------------------------------------------------------------------

    def _aircraft(self) -> tuple[NDArray[np.bool_], Array, NDArray[np.bool_]]:
        """The Caravan's engine cowling at the left edge and its nose gear below, as the frames show them."""
        c = self.xcam
        x = np.arange(c.width, dtype=np.float32)[None, :] / c.width
        y = np.arange(c.height_px, dtype=np.float32)[:, None] / c.height_px
        # cowling: the right part of a tall ellipse centered off the left edge, white; below it the dark
        # lower cowling and the nose gear's strut and wheel
        e = ((x + 0.075) / 0.22) ** 2 + ((y - 0.47) / 0.27) ** 2
        nose = e < 1.0
        shade = np.clip(1.0 - 0.22 * e ** 4 - 0.25 * np.clip(y - 0.6, 0, 1), 0.5, 1.0).astype(np.float32)
        lower = (((x + 0.04) / 0.13) ** 2 + ((y - 0.74) / 0.16) ** 2 < 1.0) & ~nose
        strut = (np.abs(x - 0.03) < 0.018) & (y > 0.78)
        wheel = ((x - 0.012) / 0.035) ** 2 + ((y - 0.95) / 0.07) ** 2 < 1.0
        gear = lower | strut | wheel
        return nose, np.broadcast_to(shade, nose.shape).astype(np.float32), gear

    def _light_positions(self) -> dict[str, NDArray[np.float64]]:
        st = self.style
        half = st.runway_width / 2 + 0.6
        xs = np.arange(0.0, st.runway_length + 1, 61.0)  # edge lights every 200 ft
        edge = np.concatenate([np.column_stack([xs, np.full_like(xs, half)]),
                               np.column_stack([xs, np.full_like(xs, -half)])])
        xc = np.arange(20.0, st.runway_length - 19, 15.2)  # centerline lights every 50 ft
        centre = np.column_stack([xc, np.zeros_like(xc)])
        ys = np.linspace(-half, half, 12)
        ends = np.concatenate([np.column_stack([np.zeros_like(ys), ys]),
                               np.column_stack([np.full_like(ys, st.runway_length), ys])])
        return {"edge": edge, "centre": centre, "ends": ends}

    # -- rendering ----------------------------------------------------------------------------------

    def render(self, poses: Poses, rng: np.random.Generator, *, noise: bool = True) -> NDArray[np.uint8]:
        c = self.xcam
        out = np.empty((len(poses), c.height_px, c.width, 3), dtype=np.uint8)
        # the weather draws from a stream of its own, so that every other draw is the plain scene's
        fx = rng.spawn(1)[0] if self.weather else None
        for i in range(len(poses)):
            out[i] = self._render_xplane(poses, i, rng, noise, fx)
        return out

    def _jitter(self, rng: np.random.Generator | None, half: float) -> float:
        return float(rng.uniform(-half, half)) if self.randomize and rng is not None else 0.0

    def _pose_camera(self, d: float, theta_deg: float, s: float, rng: np.random.Generator | None) -> tuple[
            float, tuple[float, float, float], tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]:
        """The camera of one image: focal length (px), position ``(X, Y, Z)`` and the world directions of its
        forward, right and image-down axes; jittered from ``rng`` (``None``: the nominal camera)."""
        c = self.xcam
        f = c.focal_px * (1 + self._jitter(rng, c.focal_jitter))
        horizon = c.horizon_frac + self._jitter(rng, c.horizon_jitter)
        pitch = math.atan((0.5 - horizon) * c.height_px / f)
        roll = math.radians(self._jitter(rng, c.roll_jitter_deg))
        h = c.height_m + self._jitter(rng, c.height_jitter_m)
        th = math.radians(theta_deg)
        yaw = th - math.radians(c.mount_yaw_deg + self._jitter(rng, c.yaw_jitter_deg))
        mount = c.mount_right_m + self._jitter(rng, c.mount_jitter_m)
        # the mount is to the right of the aircraft: right is (sin th, -cos th) with Y to the left
        xc, yc = s + mount * math.sin(th), d - mount * math.cos(th)
        cp, sp, ca, sa = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
        fw = np.array([cp * ca, cp * sa, -sp])
        rt = np.array([sa, -ca, 0.0])
        dn = np.array([-sp * ca, -sp * sa, -cp])
        rt, dn = math.cos(roll) * rt + math.sin(roll) * dn, -math.sin(roll) * rt + math.cos(roll) * dn
        return f, (xc, yc, h), (fw, rt, dn)

    def project(self, d: float, theta_deg: float, s: float, X: float, Y: float, Z: float = 0.0) -> tuple[
            float, float] | None:
        """Pixel ``(u, v)`` of world point ``(X, Y, Z)`` seen by the nominal camera from pose ``(d, theta, s)``
        (``Y`` to the left, TaxiNet's ``d``); ``None`` behind the camera."""
        c = self.xcam
        f, (xc, yc, h), (fw, rt, dn) = self._pose_camera(d, theta_deg, s, None)
        rel = np.array([X - xc, Y - yc, Z - h])
        z = float(rel @ fw)
        if z <= 1e-6:
            return None
        return (c.width - 1) / 2 + f * float(rel @ rt) / z, (c.height_px - 1) / 2 + f * float(rel @ dn) / z

    def _render_xplane(self, poses: Poses, i: int, rng: np.random.Generator, noise: bool,
                       fx: np.random.Generator | None = None) -> NDArray[np.uint8]:
        c, st = self.xcam, self.style
        cond = str(poses.condition[i])
        cloud = int(poses.cloud[i])
        night = cond == "night"
        wx = _Weather.draw(fx, cond, cloud) if fx is not None else None
        # the camera of this image
        f, (xc, yc, h), (fw, rt, dn) = self._pose_camera(float(poses.d[i]), float(poses.theta[i]),
                                                         float(poses.s[i]), rng)
        th = math.radians(float(poses.theta[i]))
        u, v = self._u, self._v
        Dx = np.float32(f * fw[0]) + np.float32(rt[0]) * u + np.float32(dn[0]) * v
        Dy = np.float32(f * fw[1]) + np.float32(rt[1]) * u + np.float32(dn[1]) * v
        Dz = np.float32(f * fw[2]) + np.float32(rt[2]) * u + np.float32(dn[2]) * v
        horiz = np.hypot(Dx, Dy)
        ground = Dz < -1e-4 * horiz
        t = np.where(ground, h / np.maximum(-Dz, 1e-6), 0.0).astype(np.float32)
        X = xc + t * Dx
        Y = yc + t * Dy
        dist = np.minimum(t * horiz, 20_000.0)
        elev = np.arctan2(Dz, horiz)  # ray elevation, radians (< 0 on the ground)

        # -- ground albedo
        half = st.runway_width / 2
        absY = np.abs(Y)
        on_rwy = ground & (absY <= half) & (X >= 0) & (X <= st.runway_length)
        fade = np.exp(-dist / 80.0)
        ti = ((X * 4).astype(np.int64) & 511) * 512 + ((Y * 4).astype(np.int64) & 511)
        grain = self._tex.ravel()[ti] * fade
        pi = ((X * 0.05).astype(np.int64) & 255) * 256 + ((Y * 0.2).astype(np.int64) & 255)
        patch = self._patch.ravel()[pi]
        tone = rng.uniform(0.44, 0.6)
        asphalt = tone * (1 + rng.uniform(0.08, 0.2) * grain + 0.06 * patch)
        # rubber: tire tracks across the centre band, dense in both touchdown zones, lighter elsewhere
        wander = 0.6 * np.sin(X * 0.013 + rng.uniform(0, 6.3)) + 0.25 * np.sin(X * 0.05 + rng.uniform(0, 6.3))
        track = self._tracks[((Y + wander) * 22.0).astype(np.int64) & 1023]  # tracks of 0.2 to 0.5 m
        # streaks start and stop: an elongated mottle (2 m along the runway, 0.25 m across)
        mi = ((X * 0.5).astype(np.int64) & 511) * 512 + ((Y * 4.0 + 97).astype(np.int64) & 511)
        mottle = np.clip(0.5 + 1.2 * self._tex.ravel()[mi], 0, 1)
        xs = np.minimum(X, st.runway_length - X)
        zone = np.exp(-np.square((xs - rng.uniform(150, 500)) / rng.uniform(250, 600)))
        density = rng.uniform(0.6, 1.2) * zone + rng.uniform(0.05, 0.25)
        envelope = np.exp(-np.square(absY / rng.uniform(6.0, 10.0)) ** 2)
        rubber = np.clip(density * envelope * (0.45 + 0.8 * track) * (0.4 + 0.9 * mottle), 0, 1)
        # far away the tracks blur into a band: keep their mean, lose their contrast
        far = np.exp(-dist / 300.0)
        rubber = rubber * far + np.clip(density * envelope * 0.6, 0, 1) * (1 - far)
        asphalt = asphalt * (1 - rng.uniform(0.6, 0.85) * rubber)
        phase = np.mod(X - rng.uniform(0, 61.0), st.stripe_length + st.stripe_gap)
        cl_w = rng.uniform(0.45, 0.9) / 2
        paint = (absY <= cl_w) & (phase < st.stripe_length) & (X > 230.0) & (X < st.runway_length - 230.0)
        paint |= absY >= half - st.edge_line_width
        if rng.random() < 0.7:  # where the markings start is not known (a displaced threshold), nor if all are there
            shift = rng.uniform(-150.0, 50.0)
            paint |= _segments_mask(np.where(X < st.runway_length / 2, X - shift, X + shift), Y, self._boxes)
        paint &= on_rwy
        paint_lum = rng.uniform(0.72, 0.9) * (1 - 0.5 * rubber) * (1 + 0.05 * grain)
        lum = np.where(paint, paint_lum, asphalt)
        if wx is not None and wx.wet:  # wet pavement: darker, the paint less bright against it
            lum = wx.wet_dark * (asphalt + wx.wet_contrast * (lum - asphalt))
        terrain_rgb = np.array([0.62, 0.60, 0.50]) * rng.uniform(0.8, 1.1) + rng.uniform(-0.03, 0.03, 3)
        terrain = (1 + 0.18 * grain + 0.12 * patch)[..., None] * terrain_rgb.astype(np.float32)
        asphalt_rgb = np.array([1.0, 0.99, 0.96], dtype=np.float32) * np.float32(1 + rng.uniform(-0.03, 0.03))
        albedo = np.where(on_rwy[..., None], lum[..., None] * asphalt_rgb, terrain)

        # -- light
        sun = {"morning": (1.02, 0.98, 0.92), "afternoon": (1.05, 1.04, 1.02), "night": (0.03, 0.03, 0.045)}[
            "night" if night else "morning" if cond == "morning" else "afternoon"]
        overcast = {0: 0.0, 1: 0.05, 2: 0.2, 3: 0.45, 4: 1.0}[cloud]
        light = np.array(sun, dtype=np.float32) * np.float32(1 - 0.35 * overcast) * np.float32(rng.uniform(0.85, 1.1))
        if cond == "overcast":
            light *= np.float32(0.95)
        rgb = albedo * light
        if wx is not None and wx.shadows:
            rgb = rgb * self._shade(wx, poses, i, X, Y, ground, dist)[..., None]
        if night:  # the taxi light: a cone ahead of the aircraft
            ahead = (X - float(poses.s[i])) * math.cos(th) + (Y - float(poses.d[i])) * math.sin(th)
            side = -(X - float(poses.s[i])) * math.sin(th) + (Y - float(poses.d[i])) * math.cos(th)
            beam = rng.uniform(0.25, 0.8) * np.exp(-np.maximum(ahead, 0) / rng.uniform(20, 40)) * np.exp(
                -np.square(side / np.maximum(ahead * 0.45, 1.0))) * (ahead > 3)
            rgb = rgb + albedo * (beam * ground)[..., None] * np.array([1.0, 0.95, 0.85], dtype=np.float32)
        # -- sky and haze
        if night:
            zenith, near = np.array([0.005, 0.007, 0.02]), np.array([0.03, 0.035, 0.06])
        else:
            zenith = np.array([0.50, 0.68, 0.90]) * (1 - overcast) + np.array([0.66, 0.68, 0.70]) * overcast
            near = np.array([0.84, 0.90, 0.95]) * (1 - overcast) + np.array([0.76, 0.77, 0.78]) * overcast
            if cond == "morning":
                near = near * np.array([1.02, 1.0, 0.96])
        zenith = zenith * rng.uniform(0.92, 1.06) * rng.uniform(0.97, 1.03, 3)
        near = near * rng.uniform(0.95, 1.04) * rng.uniform(0.98, 1.02, 3)
        e = np.clip(elev / 0.45, 0, 1)[..., None] ** 0.6
        sky = near * (1 - e) + zenith * e
        if 0 < cloud < 4 and not night:
            ci = ((self._u * 0.6 + rng.uniform(0, 512)).astype(np.int64) & 511) * 512 + (
                (np.maximum(elev, 1e-3) ** -0.7 * 6 + rng.uniform(0, 512)).astype(np.int64) & 511)
            cover = np.clip(self._tex.ravel()[ci] * 1.5 + {1: -1.0, 2: -0.3, 3: 0.3}[cloud], 0, 1)[..., None]
            sky = sky * (1 - 0.8 * cover) + np.array([0.93, 0.93, 0.94]) * 0.8 * cover
        # the distant treeline and buildings: a thin dark band just above the horizon
        az = (self._u * 2.0 + rng.uniform(0, 2048)).astype(np.int64) & 1023
        band = (0.004 + 0.004 * (self._tracks[az] + 1)) * (f / c.focal_px)
        treeline = (~ground) & (elev < band)
        vis = rng.uniform(6000, 25000) * (1 - 0.75 * overcast)  # overcast: 1.5 to 6 km
        if not night and rng.random() < 0.15 + 0.25 * overcast:  # fog, likelier under an overcast
            vis = rng.uniform(500, 3000)
        if wx is not None and wx.wet:
            vis = min(vis, wx.rain_vis)
        haze = (1 - np.exp(-dist / vis))[..., None]
        haze_rgb = near
        rgb = np.where(ground[..., None], rgb * (1 - haze) + haze_rgb * haze * (light.mean() if night else 1.0), sky)
        if wx is not None and wx.wet:  # the wet runway mirrors the sky toward the horizon
            mirror = wx.mirror * np.clip(1 + elev / 0.12, 0, 1) ** 2 * (0.55 + 0.45 * np.clip(patch + 0.5, 0, 1))
            mirror = (mirror * on_rwy)[..., None]
            rgb = rgb * (1 - mirror) + near * mirror
        tree_rgb = np.array([0.42, 0.43, 0.38]) * (0.15 if night else 1.0)
        rgb = np.where(treeline[..., None], tree_rgb * 0.7 + near * 0.3, rgb)
        # -- aircraft parts
        nose_rgb = np.array([0.93, 0.92, 0.88], dtype=np.float32) * light
        rgb = np.where(self._nose[..., None], nose_rgb * self._nose_shade[..., None], rgb)
        rgb = np.where(self._gear[..., None], np.float32(rng.uniform(0.12, 0.3)) * light + np.float32(0.01), rgb)
        rgb = rgb.astype(np.float32)
        if night:
            self._draw_lights(rgb, rng, xc, yc, h, fw, rt, dn, f)
        # -- sensor: exposure, white balance, gamma, vignetting, blur, noise
        rgb *= np.float32(rng.uniform(0.88, 1.12)) * rng.uniform(0.96, 1.04, 3).astype(np.float32)
        rgb = np.clip(rgb, 0, 1) ** np.float32(rng.uniform(0.9, 1.1))
        r2 = (np.square(self._u / c.width) + np.square(self._v / c.width))[..., None]
        rgb *= np.float32(1) - np.float32(rng.uniform(0, 0.5)) * r2
        if wx is not None and wx.drops:
            _lens_drops(rgb, wx)
        rgb *= 255
        if noise:
            a = np.float32(0.25 * min(1.0, rng.uniform(0.0, 1.3)))
            if a > 0.01:
                rgb[1:-1] = (1 - 2 * a) * rgb[1:-1] + a * (rgb[:-2] + rgb[2:])
                rgb[:, 1:-1] = (1 - 2 * a) * rgb[:, 1:-1] + a * (rgb[:, :-2] + rgb[:, 2:])
            sigma = (7.0 if night else 2.5) * rng.uniform(0.3, 1.5)
            bank = self._noise_bank
            k = int(rng.integers(0, bank.size - rgb.size))
            rgb += np.float32(sigma) * bank[k:k + rgb.size].reshape(rgb.shape)
        img = np.clip(rgb, 0, 255).astype(np.uint8)
        if noise and rng.random() < 0.3:
            img = _jpeg(img, int(rng.integers(55, 96)))
        return img

    def _shade(self, wx: _Weather, poses: Poses, i: int, X: Array, Y: Array, ground: NDArray[np.bool_],
               dist: Array) -> Array:
        """The share of direct light each ground point gets: the aircraft's own shadow under a low sun
        behind it (wing, fuselage, tailplane), and the soft shadows of broken clouds."""
        shade = np.ones(X.shape, dtype=np.float32)
        if wx.cloud_shadow > 0:
            ci = ((X * 0.004 + wx.cloud_phase[0]).astype(np.int64) & 255) * 256 + (
                (Y * 0.004 + wx.cloud_phase[1]).astype(np.int64) & 255)
            cover = np.clip(self._patch.ravel()[ci] * 3.0 + wx.cloud_bias, 0, 1)
            shade *= 1 - wx.cloud_shadow * cover * ground
        if wx.sun_shadow > 0:
            # the shadow lies within _SHADOW_REACH of the camera: only those points are looked at
            near = np.flatnonzero(ground & (dist < _SHADOW_REACH))
            x, y = X.ravel()[near], Y.ravel()[near]
            s, d = float(poses.s[i]), float(poses.d[i])
            th = math.radians(float(poses.theta[i]))
            a = (x - s) * math.cos(th) + (y - d) * math.sin(th)  # the aircraft's frame: forward
            b = -(x - s) * math.sin(th) + (y - d) * math.cos(th)  # and left
            # the shadow of a part at height z lies z * cot(E) down-sun of it, in the aircraft's frame
            psi = wx.sun_azimuth - th
            ua, ub = math.cos(psi) / math.tan(wx.sun_elevation), math.sin(psi) / math.tan(wx.sun_elevation)
            hit = _caravan_shadow(a, b, ua, ub)
            shade.ravel()[near[hit]] *= np.float32(1 - wx.sun_shadow)
        return shade

    def _draw_lights(self, rgb: Array, rng: np.random.Generator, xc: float, yc: float, h: float,
                     fw: NDArray[np.float64], rt: NDArray[np.float64], dn: NDArray[np.float64], f: float) -> None:
        """Runway lights as small glowing points (in place): edge lights white, centerline white (red near
        the far end), threshold green and end red; sometimes the centerline lights are off."""
        c = self.xcam
        H, W = c.height_px, c.width
        cx, cy = (W - 1) / 2, (H - 1) / 2
        on = rng.uniform(0.5, 1.3)
        groups = [("edge", (1.0, 0.93, 0.75), 0.3), ("ends", (0.3, 1.0, 0.4), 0.3)]
        if rng.random() < 0.7:
            groups.append(("centre", (1.0, 0.95, 0.85), 0.02))
        for name, colour, z in groups:
            pts = self._lights[name]
            rel = np.column_stack([pts[:, 0] - xc, pts[:, 1] - yc, np.full(len(pts), z - h)])
            zc = rel @ fw
            keep = zc > 2.0
            rel, zc = rel[keep], zc[keep]
            if not len(zc):
                continue
            px = cx + f * (rel @ rt) / zc
            py = cy + f * (rel @ dn) / zc
            inside = (px >= 1) & (px < W - 1) & (py >= 1) & (py < H - 1)
            col_i, row_i = px[inside].astype(np.intp), py[inside].astype(np.intp)
            bright = on * np.clip(120.0 / (zc[inside] + 60.0), 0.3, 1.6)
            col = np.asarray(colour, dtype=np.float32)
            for dy, dx, w in ((0, 0, 1.0), (0, 1, 0.35), (0, -1, 0.35), (1, 0, 0.35), (-1, 0, 0.35)):
                np.add.at(rgb, (row_i + dy, col_i + dx), (w * bright)[:, None] * col[None, :])


#: The Cessna 208B's parts that cast a shadow, as boxes ``(a0, a1, b0, b1, z)`` in the aircraft's frame
#: (meters forward and left of the reference point, at height ``z``): the high wing (15.9 m span, 1.6 m
#: chord), the fuselage at four heights, the cowling, the tailplane (6.2 m span).
_CARAVAN = ((-0.6, 1.0, -7.95, 7.95, 2.9),
            *((-7.0, 3.0, -0.8, 0.8, z) for z in (0.9, 1.5, 2.1, 2.6)),
            (3.0, 4.8, -0.65, 0.65, 1.4),
            (-7.9, -6.3, -3.1, 3.1, 2.2))
#: No part of that shadow is farther from the camera: the highest part (2.9 m) at the lowest sun (6 deg)
#: lies 27.6 m down-sun, the parts reach 8 m sideways and 7.9 m back, the camera is 2.2 m off the reference.
_SHADOW_REACH = 45.0


def _caravan_shadow(a: NDArray[np.floating[Any]], b: NDArray[np.floating[Any]], ua: float,
                    ub: float) -> NDArray[np.bool_]:
    """Which ground points ``(a, b)`` (the aircraft's frame) lie in the shadow of a :data:`_CARAVAN` part, the
    sun casting ``(ua, ub)`` meters of shadow per meter of height."""
    hit = np.zeros(np.shape(a), dtype=bool)
    for a0, a1, b0, b1, z in _CARAVAN:
        pa, pb = a - z * ua, b - z * ub
        hit |= (pa >= a0) & (pa <= a1) & (pb >= b0) & (pb <= b1)
    return hit


@dataclass(frozen=True)
class _Weather:
    """The draws of scene ``xplane-v2``'s weather for one image: X-Plane's afternoons and overcasts are
    harder than its mornings (the NASA ULI ResNet-18: normalized MSE 0.020 morning, 0.038 afternoon, 0.055
    overcast); the plain scene has no shadow and no rain at all.

    * afternoon, sun out (cloud types 0-2, and half of the broken skies): the sun low (6 to 25 deg) and
      behind (its azimuth within 45 deg of straight behind, so the shadows fall ahead): the aircraft's own
      shadow on the pavement, 50 to 70% darker;
    * scattered and broken skies by day: the soft shadows of the clouds;
    * overcast: rain two times in three: wet pavement (darker, paint contrast down by a fifth to a half), the
      sky mirrored toward the horizon, visibility down to 0.4 to 3 km, and drops on the lens.
    """

    sun_shadow: float = 0.0
    sun_azimuth: float = 0.0  # radians from the runway's direction, toward the left (+Y): where shadows fall
    sun_elevation: float = 0.3
    cloud_shadow: float = 0.0
    cloud_bias: float = 0.0
    cloud_phase: tuple[float, float] = (0.0, 0.0)
    wet: bool = False
    wet_dark: float = 1.0
    wet_contrast: float = 1.0
    mirror: float = 0.0
    rain_vis: float = 1e9
    drops: tuple[tuple[float, float, float, float], ...] = ()  # (x, y, radius in px, brightness), each a drop

    @property
    def shadows(self) -> bool:
        """Whether any light is taken from the ground (the sun's or the clouds' shadows)."""
        return self.sun_shadow > 0 or self.cloud_shadow > 0

    @classmethod
    def draw(cls, rng: np.random.Generator, cond: str, cloud: int) -> _Weather:
        # a fixed number of draws per image, whatever the condition, so images stay independent of each other
        u = rng.random(16)
        drops_u = rng.random((14, 4))
        kw: dict[str, Any] = {}
        if cond == "afternoon" and (cloud <= 2 or (cloud == 3 and u[0] < 0.5)):
            kw.update(sun_shadow=0.5 + 0.2 * u[1], sun_azimuth=math.radians(-45 + 90 * u[2]),
                      sun_elevation=math.radians(6 + 19 * u[3]))
        if cond in ("morning", "afternoon") and cloud in (2, 3):
            kw.update(cloud_shadow=(0.25 + 0.2 * u[4]) * (1.0 if cloud == 3 else 0.6), cloud_bias=-1.0 + 0.8 * u[5],
                      cloud_phase=(256 * u[6], 256 * u[7]))
        if cond == "overcast" and u[8] < 2 / 3:
            n = 3 + int(u[9] * 12)
            drops = tuple((float(x), float(y), 3 + 11 * float(r), 0.9 + 0.25 * float(b))
                          for x, y, r, b in drops_u[:n])
            kw.update(wet=True, wet_dark=0.65 + 0.2 * u[10], wet_contrast=0.5 + 0.3 * u[11], mirror=0.3 + 0.4 * u[12],
                      rain_vis=400 + 2600 * u[13], drops=drops)
        return cls(**kw)


def _lens_drops(rgb: Array, wx: _Weather) -> None:
    """Rain drops on the lens (in place): round patches where the image is a blurred, brighter copy of itself."""
    H, W = rgb.shape[:2]
    k = 9  # the blur: the mean over an 18 x 18 box
    pad = np.pad(rgb, ((k, k), (k, k), (0, 0)), mode="edge")
    cs = np.zeros((H + 2 * k + 1, W + 2 * k + 1, 3), dtype=np.float32)
    np.cumsum(np.cumsum(pad, 0), 1, out=cs[1:, 1:])
    for x, y, r, b in wx.drops:
        cx, cy = x * W, y * H
        y0, y1 = max(0, int(cy - r)), min(H, int(cy + r) + 1)
        x0, x1 = max(0, int(cx - r)), min(W, int(cx + r) + 1)
        if y0 >= y1 or x0 >= x1:
            continue
        yy, xx = np.ogrid[y0:y1, x0:x1]
        m = np.square(xx - cx) + np.square(yy - cy) < r * r
        box = (cs[y0 + 2 * k:y1 + 2 * k, x0 + 2 * k:x1 + 2 * k] - cs[y0:y1, x0 + 2 * k:x1 + 2 * k]
               - cs[y0 + 2 * k:y1 + 2 * k, x0:x1] + cs[y0:y1, x0:x1]) / np.float32((2 * k) ** 2)
        region = rgb[y0:y1, x0:x1]
        region[m] = np.minimum(box[m] * np.float32(b), 1.0)


def _tracks(rng: np.random.Generator, n: int) -> Array:
    """Periodic 1-D noise in [-1, 1] with most of its power at a few texels: narrow tracks side by side."""
    white = rng.standard_normal(n)
    k = np.exp(-0.5 * np.square(np.arange(-8, 9) / 2.5))
    smooth = np.real(np.fft.ifft(np.fft.fft(white) * np.fft.fft(np.roll(np.pad(k, (0, n - k.size)), -8))))
    return np.tanh(1.5 * smooth / smooth.std()).astype(np.float32)


def _jpeg(img: NDArray[np.uint8], quality: int) -> NDArray[np.uint8]:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=quality)
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("RGB"))
