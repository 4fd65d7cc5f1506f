"""Camera images of the synthetic world, and the visibility of every object.

Each image is rendered from the 3D scene at the camera's own timestamp and ego pose:
sky, a textured ground plane (asphalt, paint, pavement, car park, verge: the ground raster
painted from the scene's street map, with distance haze), then every object as shaded box
faces with a per-pixel z-buffer (the depth of a face at a pixel comes from its plane, so
occlusion is exact for boxes).
The z-buffer's object-id image gives each object's visible pixel count; the count of its
own silhouette (rendered alone) is the denominator of its visible fraction.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from car1_data.conventions import invert
from car1_data.synth import streetmap as S
from car1_data.synth import world as W
from car1_data.synth.rig import Camera

NEAR = 0.05  # metres: faces are clipped to z >= NEAR in the camera frame
BG_SCALE = 4  # the smooth background is computed at 1/4 resolution and upsampled
MAX_RANGE = 150.0

# Box corners in the object frame (x along the length, y along the width), unit half-sizes;
# corner index = 4 * (x < 0) + 2 * (y < 0) + (z < 0).
_CORNERS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)
# Faces as corner indices (a loop) and outward normals in the object frame; no bottom face.
_FACES = (
    ((0, 1, 3, 2), (1.0, 0.0, 0.0)),  # front  x+
    ((4, 6, 7, 5), (-1.0, 0.0, 0.0)),  # back   x-
    ((0, 4, 5, 1), (0.0, 1.0, 0.0)),  # left   y+
    ((2, 3, 7, 6), (0.0, -1.0, 0.0)),  # right  y-
    ((0, 2, 6, 4), (0.0, 0.0, 1.0)),  # top    z+
)

GROUND_OFFROAD, GROUND_ROAD, GROUND_PAVEMENT, GROUND_MARKING, GROUND_YELLOW, GROUND_CARPARK = 0, 1, 2, 3, 4, 5
# verge (grass, also the median islands), asphalt, pavement, white paint, yellow paint, car-park paving
GROUND_RGB = np.array([[96, 112, 72], [78, 78, 82], [168, 156, 132], [215, 215, 210], [205, 175, 60],
                        [128, 98, 84]], dtype=np.float32)
_PAINT_CLASS = {S.MARKING: GROUND_MARKING, S.YELLOW: GROUND_YELLOW}
# The image's final levels, out = alpha * rendered + beta (saturating): night darkens, rain greys.
NIGHT_LEVELS, RAIN_LEVELS, DAY_LEVELS = (0.32, 6.0), (0.75, 35.0), (1.0, 0.0)


# ---------------------------------------------------------------------- ground raster

@dataclass
class GroundRaster:
    """Ground classes on a grid aligned with the map PNG's: pixel (row, col) is centred at global
    (x0 + col r, y0 + (H - row) r), the devkit's MapMask convention (it rounds x / r and
    H - y / r) shifted by the origin (x0, y0) (whole metres), and cv2's (fillPoly fills the
    pixels whose centres are inside)."""

    classes: np.ndarray  # (H, W) uint8
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        H, Wd = self.classes.shape
        col = np.round((x - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.round(H - (y - self.origin[1]) / self.resolution).astype(np.int64)
        inside = (col >= 0) & (col < Wd) & (row >= 0) & (row < H)
        out = np.zeros(x.shape, dtype=np.uint8)
        out[inside] = self.classes[row[inside], col[inside]]
        return out

    def semantic_prior(self) -> np.ndarray:
        """The map PNG's pixels: 255 on drivable surface, car parks and pavements, 0 elsewhere."""
        return np.where(self.classes != GROUND_OFFROAD, 255, 0).astype(np.uint8)


RASTER_MARGIN = 2.0  # metres of verge around the street (beyond it the lookup is verge anyway)


def build_ground_raster(street: S.StreetMap) -> GroundRaster:
    """The street's ground classes at the map's 0.1 m: pavements, then the drivable area with
    its islands cleared back to verge, the car park's paving, then the paint."""
    r = W.MAP_RESOLUTION
    lo, hi = street.footprint()
    x0, y0 = np.floor(lo - RASTER_MARGIN)
    width, height = (np.ceil((hi + RASTER_MARGIN - (x0, y0)) / r)).astype(int)
    classes = np.zeros((height, width), dtype=np.uint8)

    def to_px(poly: np.ndarray) -> np.ndarray:
        px = np.stack([(poly[:, 0] - x0) / r, height - (poly[:, 1] - y0) / r], axis=1)
        return np.round(px * 16).astype(np.int32)

    def fill(areas: list[np.ndarray], cls: int) -> None:
        cv2.fillPoly(classes, [to_px(a) for a in areas], cls, lineType=cv2.LINE_8, shift=4)

    fill([w.exterior for w in street.walkways], GROUND_PAVEMENT)
    fill([street.road.exterior, street.carpark_drivable.exterior], GROUND_ROAD)
    fill(street.road.holes, GROUND_OFFROAD)
    fill([street.carpark.exterior], GROUND_CARPARK)
    for colour, cls in _PAINT_CLASS.items():
        fill([p for p, c in street.paint if c == colour], cls)
    return GroundRaster(classes, r, (float(x0), float(y0)))


def location_prior(rasters: list[GroundRaster]) -> np.ndarray:
    """The semantic-prior PNG of one location: its scenes' rasters pasted into one image whose
    bottom-left pixel is the global origin (scenes placed apart never overlap; max to be safe)."""
    r = rasters[0].resolution
    corners = [(g.origin[0] / r + g.classes.shape[1], g.origin[1] / r + g.classes.shape[0]) for g in rasters]
    width = int(round(max(c[0] for c in corners))) + int(round(W.MAP_MARGIN / r))
    height = int(round(max(c[1] for c in corners))) + int(round(W.MAP_MARGIN / r))
    prior = np.zeros((height, width), dtype=np.uint8)
    for g in rasters:
        h, w = g.classes.shape
        col, row_bottom = int(round(g.origin[0] / r)), height - int(round(g.origin[1] / r))
        view = prior[row_bottom - h: row_bottom, col: col + w]
        np.maximum(view, g.semantic_prior(), out=view)
    return prior


# ---------------------------------------------------------------------- rendering

@dataclass
class CameraRender:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    own_px: np.ndarray  # (N,) pixels of each object's silhouette inside this image
    visible_px: np.ndarray  # (N,) pixels where the object is the nearest surface


def _texture(x: np.ndarray, y: np.ndarray, cell: float) -> np.ndarray:
    """Deterministic value noise in [-1, 1] fixed to the ground (moves with the geometry)."""
    ix = np.floor(x / cell).astype(np.int64)
    iy = np.floor(y / cell).astype(np.int64)
    h = (ix * 73856093) ^ (iy * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 8) & 255).astype(np.float32) / 127.5 - 1.0


def _background(scene: W.Scene, raster: GroundRaster, cam: Camera, cam_to_global: np.ndarray) -> np.ndarray:
    K = cam.intrinsic
    w, h = cam.width // BG_SCALE, cam.height // BG_SCALE
    u = (np.arange(w) + 0.5) * BG_SCALE - 0.5
    v = (np.arange(h) + 0.5) * BG_SCALE - 0.5
    uu, vv = np.meshgrid(u, v)
    d = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)
    dg = d @ cam_to_global[:3, :3].T
    o = cam_to_global[:3, 3]
    norm = np.linalg.norm(dg, axis=-1)
    dz = dg[..., 2] / norm
    hits = dg[..., 2] < -1e-9
    t = np.where(hits, -o[2] / np.where(hits, dg[..., 2], -1.0), np.inf)
    dist = t * norm
    hits &= dist < 2000.0
    px = o[0] + t * dg[..., 0]
    py = o[1] + t * dg[..., 1]
    img = np.empty((h, w, 3), dtype=np.float32)
    # Sky: brighter towards the horizon.
    elev = np.clip(dz, 0.0, 1.0)[..., None]
    sky_top = np.array([95, 145, 215], dtype=np.float32)
    horizon = np.array([200, 212, 228], dtype=np.float32)
    img[:] = horizon + (sky_top - horizon) * np.sqrt(elev)
    xs, ys = px[hits], py[hits]
    cls = raster.lookup(xs, ys)
    col = GROUND_RGB[cls]
    tex = 0.6 * _texture(xs, ys, 0.4) + 0.4 * _texture(xs + 0.13, ys + 0.29, 1.7)
    col = col * (1.0 + 0.07 * tex)[:, None]
    haze = (1.0 - np.exp(-dist[hits] / 220.0))[:, None]
    img[hits] = col * (1.0 - haze) + horizon * haze
    return cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_LINEAR)


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Clip a 3D polygon (K, 3) in the camera frame to z >= NEAR (Sutherland-Hodgman)."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            f = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + f * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def object_corners(centres: np.ndarray, yaws: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(N, 8, 3) global corners in this module's corner order."""
    half = np.stack([sizes[:, 1], sizes[:, 0], sizes[:, 2]], axis=1) / 2  # length, width, height
    local = _CORNERS[None] * half[:, None, :]
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y, local[..., 2]], axis=-1) + centres[:, None, :]


def _shade_pixels(scene, k, cat, base, shade, h_px, height):
    """Per-pixel colours of one face of object k: body colour with bands (windows, wheels,
    heads), times the face's shading."""
    col = np.empty((len(h_px), 3), dtype=np.float32)
    col[:] = base
    f = h_px / height
    spec = W.catalog.CATEGORY_BY_NAME[cat]
    if spec.windows:
        lo, hi = (0.45, 0.82) if cat.startswith("vehicle.bus") else (0.58, 0.9)
        col[(f > lo) & (f < hi)] = (40, 52, 66)
        col[h_px < 0.32] = (22, 22, 24)
    elif cat.startswith("human."):
        col[f > 0.86] = (205, 165, 135)
        col[f < 0.5] = (45, 45, 62)
    elif cat == "movable_object.trafficcone":
        col[(f > 0.45) & (f < 0.65)] = (240, 240, 240)
    elif cat == "movable_object.barrier":
        col[(f > 0.55) & (f < 0.8)] = (200, 30, 30)
    elif cat in ("vehicle.bicycle", "vehicle.motorcycle"):
        col[h_px < 0.6] = (30, 30, 30)
    return col * shade


def render_camera(scene: W.Scene, raster: GroundRaster, cam: Camera, ego_to_global: np.ndarray, t: float,
                  noise: np.ndarray, rng: np.random.Generator) -> CameraRender:
    cam_to_global = ego_to_global @ cam.sensor_to_ego
    global_to_cam = invert(cam_to_global)
    Wd, Ht = cam.width, cam.height
    K = cam.intrinsic
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    img = _background(scene, raster, cam, cam_to_global)

    objs = scene.objects
    n = len(objs)
    own = np.zeros(n, dtype=np.int64)
    zbuf = np.full(Ht * Wd, np.inf, dtype=np.float32)
    idbuf = np.full(Ht * Wd, -1, dtype=np.int32)
    flat_img = img.reshape(-1, 3)  # objects are painted straight over the background
    if n:
        centres, yaws, _ = scene.object_states(t)
        corners_g = object_corners(centres, yaws, objs.size)
        corners_c = corners_g @ global_to_cam[:3, :3].T + global_to_cam[:3, 3]
        R_cg = cam_to_global[:3, :3]
        amb, dif = (0.62, 0.45) if not scene.rain else (0.8, 0.25)
        for k in range(n):
            cc = corners_c[k]
            if cc[:, 2].max() < NEAR or np.linalg.norm(cc.mean(0)) > MAX_RANGE:
                continue
            c_, s_ = np.cos(yaws[k]), np.sin(yaws[k])
            faces = []
            for idx, nl in _FACES:
                n_g = np.array([nl[0] * c_ - nl[1] * s_, nl[0] * s_ + nl[1] * c_, nl[2]])
                n_c = global_to_cam[:3, :3] @ n_g
                p0 = cc[idx[0]]
                if n_c @ p0 >= 0.0:  # facing away from the camera
                    continue
                poly = _clip_near(cc[list(idx)])
                if len(poly) < 3:
                    continue
                uv = np.stack([fx * poly[:, 0] / poly[:, 2] + cx, fy * poly[:, 1] / poly[:, 2] + cy], axis=1)
                shade = amb + dif * max(0.0, float(n_g @ scene.sun))
                faces.append((uv, n_c, float(n_c @ p0), shade))
            if not faces:
                continue
            allv = np.concatenate([f[0] for f in faces])
            x0 = int(max(0, np.floor(allv[:, 0].min()) - 1))
            x1 = int(min(Wd, np.ceil(allv[:, 0].max()) + 2))
            y0 = int(max(0, np.floor(allv[:, 1].min()) - 1))
            y1 = int(min(Ht, np.ceil(allv[:, 1].max()) + 2))
            if x1 <= x0 or y1 <= y0:
                continue
            union = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
            base = objs.colour[k].astype(np.float32)
            height = objs.size[k, 2]
            for uv, n_c, cdot, shade in faces:
                pts = np.round((uv - [x0, y0]) * 16).clip(-2**26, 2**26).astype(np.int32)
                m = np.zeros_like(union)
                cv2.fillConvexPoly(m, pts, 1, lineType=cv2.LINE_8, shift=4)
                ys, xs = np.nonzero(m)
                if len(ys) == 0:
                    continue
                union |= m
                u = xs + x0
                v = ys + y0
                dx = (u - cx) / fx
                dy = (v - cy) / fy
                denom = n_c[0] * dx + n_c[1] * dy + n_c[2]
                z = (cdot / np.where(np.abs(denom) < 1e-12, 1e-12, denom)).astype(np.float32)
                flat = v * Wd + u
                closer = (z > 0) & (z < zbuf[flat])
                if not closer.any():
                    continue
                flat, z, dx, dy = flat[closer], z[closer], dx[closer], dy[closer]
                zbuf[flat] = z
                idbuf[flat] = k
                h_px = (R_cg[2, 0] * dx + R_cg[2, 1] * dy + R_cg[2, 2]) * z + cam_to_global[2, 3]
                flat_img[flat] = _shade_pixels(scene, k, objs.category[k], base, shade, h_px, height)
            own[k] = int(union.sum())
    vis = np.bincount(idbuf[idbuf >= 0], minlength=n)[:n] if n else np.zeros(0, dtype=np.int64)
    img += noise
    if scene.rain:
        img = cv2.blur(img, (3, 3))
    alpha, beta = NIGHT_LEVELS if scene.night else RAIN_LEVELS if scene.rain else DAY_LEVELS
    out = cv2.convertScaleAbs(img, alpha=alpha, beta=beta)  # saturating cast to uint8
    return CameraRender(out, own, vis.astype(np.int64))


def noise_field(rng: np.random.Generator, width: int, height: int, sigma: float = 3.0) -> np.ndarray:
    """Sensor noise, drawn once per scene and reused by its images (float32, HxWx3)."""
    return rng.normal(0.0, sigma, (height, width, 3)).astype(np.float32)
