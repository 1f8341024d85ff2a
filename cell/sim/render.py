"""Rendering what the camera sees: belt texture, objects, the calibration board, through the lens.

How: the scene is drawn top-down into a *belt-plane texture* on a fine grid (``texture_mm_per_px``)
that is fixed to the belt (so the belt, the board and objects keep their sub-pixel place on it
frame after frame), then each output pixel samples that texture with ``cv2.remap`` at the belt
point its ray hits — distorted pixel → undistorted ray → belt plane → texture coordinate.  The
ray maps are computed once per camera; per frame only a scalar belt offset is added.

Objects are pre-drawn once as premultiplied RGBA sprites in their own frame (shape, colour,
shading, print) and placed per frame with one affine warp: rotation by their yaw and a scale
about the camera's nadir that puts their top where a camera 0.8 m up sees it (parallax: a tall
object near the image edge appears further out than its footprint).  Then motion blur (belt speed
× exposure), lens shading and sensor noise.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

from cell.sim.objects import WasteObject, footprint
from cell.sim.scenario import Scenario

if TYPE_CHECKING:
    from cell.sim.camera import CameraModel
    from cell.sim.world import Board, World

TILE = 512  # belt texture tile width (px)


class Renderer:
    def __init__(self, model: "CameraModel", scenario: Scenario, rng: np.random.Generator):
        self.model = model
        self.spec = model.spec
        self.scenario = scenario
        self.rng = rng
        self.s = s = self.spec.texture_mm_per_px
        X, Y = model.plane_maps()
        self.xmin = float(X.min()) - 4 * s
        self.y_top = float(Y.max()) + 4 * s
        ymin = float(Y.min()) - 4 * s
        self.Wt = int(math.ceil((float(X.max()) + 4 * s - self.xmin) / s)) + 4
        self.Ht = int(math.ceil((self.y_top - ymin) / s)) + 2
        self.mx0 = ((X - self.xmin) / s).astype(np.float32)
        self.my0 = ((self.y_top - Y) / s).astype(np.float32)
        self.nadir = self.spec.centre_w
        self._tiles: dict[int, np.ndarray] = {}
        self._row_profile = self._make_row_profile()
        self._sprites: dict[int, np.ndarray] = {}
        self._warp_cache: dict[int, tuple] = {}
        self._board_key = None
        self._board_sprite: tuple[int, int, np.ndarray] | None = None
        h, w = self.spec.height, self.spec.width
        # lens shading: cos^4-like falloff plus an uneven light bar along the belt
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        r2 = ((u - w / 2) ** 2 + (v - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        gain = (1.0 - 0.22 * r2) * (1.0 + 0.04 * np.cos(np.pi * (v / h - 0.5)))
        g8 = np.clip(gain * 230, 0, 255).astype(np.uint8)
        self.gain3 = cv2.merge([g8, g8, g8])
        self.gain_scale = 1.0 / 230.0
        sig = self.spec.noise_sigma
        self.noise_bank = []
        if sig > 0:
            nrng = np.random.default_rng(np.random.SeedSequence([scenario.seed, 99]))
            for _ in range(3):
                n = nrng.normal(0.0, sig, (h + 32, w + 32, 3))
                self.noise_bank.append((np.clip(n, 0, 255).astype(np.uint8),
                                        np.clip(-n, 0, 255).astype(np.uint8)))

    # -- belt --------------------------------------------------------------------------------
    def _make_row_profile(self) -> np.ndarray:
        """Per-row belt look (constant along the belt): rubber, wear streaks, rails, floor."""
        r = np.random.default_rng(np.random.SeedSequence([self.scenario.seed, 7]))
        y = self.y_top - np.arange(self.Ht) * self.s
        half = self.scenario.belt_width_mm / 2
        base = 62.0 + np.convolve(r.normal(0, 3.0, self.Ht), np.ones(9) / 9, mode="same")
        prof = np.stack([base, base + 2, base + 4], 1)
        rail = (np.abs(y) > half) & (np.abs(y) <= half + 45)
        prof[rail] = (150, 152, 155)
        prof[rail] *= (0.8 + 0.2 * np.cos((np.abs(y[rail]) - half) / 45 * np.pi))[:, None]
        prof[np.abs(y) > half + 45] = (35, 36, 38)
        return prof.astype(np.float32)

    def _stains(self, k: int) -> list[tuple]:
        """Stains whose centre lies in tile k (deterministic per tile)."""
        r = np.random.default_rng(np.random.SeedSequence([self.scenario.seed, 2000, k & 0xFFFFFFFF]))
        y = self.y_top - np.arange(self.Ht) * self.s
        rows = np.nonzero(np.abs(y) <= self.scenario.belt_width_mm / 2)[0]
        out = []
        for _ in range(int(r.poisson(self.scenario.clutter * 10))):
            cx, cy = k * TILE + r.uniform(0, TILE), r.uniform(rows[0], rows[-1])
            ax, ay = r.uniform(5, 45) / self.s, r.uniform(4, 30) / self.s
            col = [(25, 45, 75), (35, 65, 45), (95, 95, 85), (15, 25, 35)][int(r.integers(4))]
            out.append((cx, cy, ax, ay, float(r.uniform(0, 180)), float(r.uniform(0.3, 1.0)), col))
        return out

    def _tile(self, k: int) -> np.ndarray:
        t = self._tiles.get(k)
        if t is not None:
            return t
        r = np.random.default_rng(np.random.SeedSequence([self.scenario.seed, 1000, k & 0xFFFFFFFF]))
        grain = r.normal(0.0, 5.0, (self.Ht, TILE)).astype(np.float32)
        grain = cv2.GaussianBlur(grain, (0, 0), 0.8)
        img = self._row_profile[:, None, :] + grain[:, :, None]
        if self.scenario.clutter > 0:
            # stains are smooth: draw and blur them at 1/4 scale, neighbours' stains included
            q, pad = 4, 160
            hq, wq = -(-self.Ht // q), (TILE + 2 * pad) // q
            wgt = np.zeros((hq, wq), np.float32)
            tint = np.zeros((hq, wq, 3), np.float32)
            for kk in (k - 1, k, k + 1):
                for cx, cy, ax, ay, ang, strength, col in self._stains(kk):
                    x = cx - k * TILE + pad
                    if -ax - 40 < x < TILE + 2 * pad + ax + 40:
                        ctr, axes = (int(x / q), int(cy / q)), (max(1, int(ax / q)), max(1, int(ay / q)))
                        cv2.ellipse(wgt, ctr, axes, ang, 0, 360, strength, -1)
                        cv2.ellipse(tint, ctr, axes, ang, 0, 360, tuple(float(c) * strength for c in col), -1)
            wgt = cv2.GaussianBlur(wgt, (0, 0), 2.0)
            tint = cv2.GaussianBlur(tint, (0, 0), 2.0)
            col = tint / np.maximum(wgt, 1e-3)[:, :, None]
            a = np.clip(wgt, 0, 1) * (0.35 + 0.4 * self.scenario.clutter)
            big = (TILE + 2 * pad, hq * q)
            a = cv2.resize(a, big, interpolation=cv2.INTER_LINEAR)[:self.Ht, pad:pad + TILE, None]
            col = cv2.resize(col, big, interpolation=cv2.INTER_LINEAR)[:self.Ht, pad:pad + TILE]
            img = img * (1 - a) + col * a
        t = np.clip(img, 0, 255).astype(np.uint8)
        if len(self._tiles) > 8:  # keep the tiles nearest the one in use (the belt moves on)
            for old in sorted(self._tiles, key=lambda kk: -abs(kk - k))[:-6]:
                del self._tiles[old]
        self._tiles[k] = t
        return t

    def _belt(self, c0: int) -> np.ndarray:
        """The belt texture under the window starting at absolute column c0 (a reused buffer)."""
        if getattr(self, "_tex", None) is None:
            self._tex = np.empty((self.Ht, self.Wt, 3), np.uint8)
        tex = self._tex
        col = 0
        while col < self.Wt:
            k, off = divmod(c0 + col, TILE)
            n = min(TILE - off, self.Wt - col)
            tex[:, col:col + n] = self._tile(k)[:, off:off + n]
            col += n
        return tex

    # -- objects -----------------------------------------------------------------------------
    def sprite(self, obj: WasteObject) -> np.ndarray:
        """The object seen from above in its own frame: premultiplied BGRA, long axis along +col."""
        sp = self._sprites.get(obj.oid)
        if sp is None:
            sp = make_sprite(obj, self.s)
            self._sprites[obj.oid] = sp
        return sp

    def _warped(self, obj: WasteObject, M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The sprite rotated and scaled for this object (cached: on the belt only the translation
        changes from frame to frame), with its origin offset and 3-channel inverse alpha."""
        key = (obj.oid, obj.yaw, obj.base_z)
        hit = self._warp_cache.get(obj.oid)
        if hit is not None and hit[0] == key:
            return hit[1]
        sp = self.sprite(obj)
        h, w = sp.shape[:2]
        A = M[:, :2]
        corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], float) @ A.T
        lo = np.floor(corners.min(0)).astype(int) - 1
        hi = np.ceil(corners.max(0)).astype(int) + 1
        Mr = np.zeros((2, 3))
        Mr[:, :2] = A
        Mr[:, 2] = -lo
        warped = cv2.warpAffine(sp, Mr, (int(hi[0] - lo[0]), int(hi[1] - lo[1])), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        inv = 255 - warped[:, :, 3]
        val = (np.ascontiguousarray(warped[:, :, :3]), cv2.merge([inv, inv, inv]), lo)
        self._warp_cache[obj.oid] = (key, val)
        return val

    def _blit(self, tex: np.ndarray, obj: WasteObject, M: np.ndarray) -> None:
        """Composite the object at the affine M's translation, rounded to the texture grid
        (≤ 0.25 texture px ≈ 0.13 mm of placement error)."""
        rgb, inv3, lo = self._warped(obj, M)
        x0 = int(round(M[0, 2])) + int(lo[0])
        y0 = int(round(M[1, 2])) + int(lo[1])
        h, w = rgb.shape[:2]
        xa, ya = max(x0, 0), max(y0, 0)
        xb, yb = min(x0 + w, tex.shape[1]), min(y0 + h, tex.shape[0])
        if xb <= xa or yb <= ya:
            return
        roi = tex[ya:yb, xa:xb]
        sl = (slice(ya - y0, yb - y0), slice(xa - x0, xb - x0))
        roi[:] = cv2.add(cv2.multiply(roi, inv3[sl], scale=1 / 255.0), rgb[sl])

    def _place(self, obj: WasteObject, c0: int) -> np.ndarray:
        """Affine sprite → texture for an object on the belt (with parallax about the nadir)."""
        s = self.s
        sp = self.sprite(obj)
        h, w = sp.shape[:2]
        c, sn = math.cos(math.radians(obj.yaw)), math.sin(math.radians(obj.yaw))
        cxs, cys = (w - 1) / 2.0, (h - 1) / 2.0
        b0 = np.array([obj.bx / s - c0 - c * cxs - sn * cys, (self.y_top - obj.y) / s + sn * cxs - c * cys])
        A = np.array([[c, sn], [-sn, c]])
        H = self.nadir[2]
        h_eff = min(obj.base_z + 0.8 * obj.height, 0.9 * H)
        k = H / (H - h_eff)
        # nadir in texture coordinates of this frame (the belt moved under the camera)
        N = np.array([(self.nadir[0] - self._travel) / s - c0, (self.y_top - self.nadir[1]) / s])
        M = np.zeros((2, 3))
        M[:, :2] = k * A
        M[:, 2] = k * b0 + (1 - k) * N
        return M

    # -- the board ---------------------------------------------------------------------------
    def _board(self, board: "Board") -> tuple[int, int, np.ndarray]:
        key = (board.bx, board.y, board.yaw)
        if self._board_key != key:
            self._board_sprite = make_board_sprite(board, self.s, self.y_top)
            self._board_key = key
        return self._board_sprite

    # -- frame -------------------------------------------------------------------------------
    def render(self, world: "World", t_ns: int, travel: float | None = None) -> np.ndarray:
        """One frame of ``world`` with the belt at ``travel`` (default: where it is now)."""
        s = self.s
        self._travel = travel = world.travel if travel is None else travel
        c0 = int(math.floor((self.xmin - travel) / s)) - 1
        tex = self._belt(c0)
        if world.board is not None and world.board.on_belt:
            bc, br, bsp = self._board(world.board)
            x0, y0 = bc - c0, br
            hh, ww = bsp.shape[:2]
            xa, xb = max(x0, 0), min(x0 + ww, self.Wt)
            ya, yb = max(y0, 0), min(y0 + hh, self.Ht)
            if xa < xb and ya < yb:
                part = bsp[ya - y0:yb - y0, xa - x0:xb - x0]
                roi = tex[ya:yb, xa:xb]
                inv = 255 - part[:, :, 3]
                roi[:] = cv2.add(cv2.multiply(roi, cv2.merge([inv, inv, inv]), scale=1 / 255.0), part[:, :, :3])
        lo, hi = c0 * s - 300.0, (c0 + self.Wt) * s + 300.0
        objs = [o for o in world.objects if o.state == "belt" and lo <= o.bx <= hi]
        objs.sort(key=lambda o: (not o.distractor, o.base_z, o.oid))
        for o in objs:
            self._blit(tex, o, self._place(o, c0))
        alive = {o.oid for o in world.objects}
        if len(self._sprites) > 4 * len(alive) + 16:
            self._sprites = {k: v for k, v in self._sprites.items() if k in alive}
            self._warp_cache = {k: v for k, v in self._warp_cache.items() if k in alive}
        off = np.float32((self.xmin - travel) / s - c0)
        out = cv2.remap(tex, self.mx0 + off, self.my0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # motion blur: the belt moves about along +u during the exposure
        blur_px = abs(world.belt_speed_mm_s) * self.spec.exposure_ms / 1000.0 * self.spec.fx / self.nadir[2]
        if blur_px >= 1.5:
            out = cv2.blur(out, (int(round(blur_px)), 1))
        out = cv2.multiply(out, self.gain3, scale=self.gain_scale)
        if self.noise_bank:
            pos, neg = self.noise_bank[int(self.rng.integers(len(self.noise_bank)))]
            dy, dx = (int(v) for v in self.rng.integers(0, 32, 2))
            h, w = out.shape[:2]
            out = cv2.subtract(cv2.add(out, pos[dy:dy + h, dx:dx + w]), neg[dy:dy + h, dx:dx + w])
        return out


# -- sprite drawing ------------------------------------------------------------------------------
def _grid(w: int, h: int, s: float) -> tuple[np.ndarray, np.ndarray]:
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    lx = (np.arange(w) - cx) * s
    ly = (cy - np.arange(h)) * s
    return np.meshgrid(lx, ly)


def make_sprite(obj: WasteObject, s: float) -> np.ndarray:
    """Premultiplied BGRA sprite of ``obj`` at ``s`` mm/px (a soft contact shadow included)."""
    r = np.random.default_rng(obj.seed)
    pad = 6.0
    w = int(math.ceil((obj.length + 2 * pad) / s)) | 1
    h = int(math.ceil((obj.width + 2 * pad) / s)) | 1
    LX, LY = _grid(w, h, s)
    # outline (the object's own frame: yaw 0, centred)
    yaw, obj.yaw = obj.yaw, 0.0
    poly = footprint(obj, 0.0, 0.0)
    obj.yaw = yaw
    pix = np.stack([poly[:, 0] / s + (w - 1) / 2.0, (h - 1) / 2.0 - poly[:, 1] / s], 1)
    m8 = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m8, [np.round(pix * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    mask = m8.astype(np.float32) / 255.0
    col = np.array(obj.colour, np.float32)
    L2, W2 = obj.length / 2, obj.width / 2
    alpha = 1.0
    shape = obj.shape
    if shape in ("bottle", "can"):
        t = np.clip(LY / W2, -1, 1)
        shade = 0.45 + 0.5 * np.sqrt(1 - t * t)
        spec = (0.55 if shape == "can" else 0.4) * np.exp(-((t - 0.35) / 0.12) ** 2)
        img = col * shade[:, :, None] + 255 * spec[:, :, None]
        if shape == "can":
            rim = (np.abs(np.abs(LX) - (L2 - 3.0)) < 1.2)
            img[rim] *= 0.55
            if r.random() < 0.8:  # printed label band
                lab = np.array([(40, 40, 200), (200, 60, 30), (30, 160, 30), (20, 20, 20), (0, 200, 230)][int(r.integers(5))], np.float32)
                band = (np.abs(LX) < L2 - 8) & (np.sin(LX / r.uniform(6, 14) + r.uniform(0, 6)) > 0.2)
                img[band] = (lab * shade[band][:, None] + 200 * spec[band][:, None])
        else:
            if r.random() < 0.7:
                lab = np.array([(30, 30, 200), (220, 120, 20), (240, 240, 240), (30, 150, 30)][int(r.integers(4))], np.float32)
                band = (LX > -0.35 * obj.length) & (LX < 0.05 * obj.length)
                img[band] = lab * shade[band][:, None] + 120 * spec[band][:, None]
            cap = LX > L2 - 0.06 * obj.length
            img[cap] = np.array([(200, 80, 20), (240, 240, 240), (20, 20, 180), (30, 140, 30)][int(r.integers(4))], np.float32) * shade[cap][:, None]
            alpha = np.where((LX > -0.35 * obj.length) & (LX < 0.05 * obj.length), 0.95,
                             0.75 if obj.translucent and obj.label == "plastic_bottle" else 0.9)
            alpha = np.where(cap, 1.0, alpha)
    elif shape == "fruit":
        rr = np.clip((LX / L2) ** 2 + (LY / W2) ** 2, 0, 1)
        shade = 0.4 + 0.6 * np.sqrt(1 - rr)
        hl = 0.35 * np.exp(-(((LX + 0.3 * L2) / (0.2 * L2)) ** 2 + ((LY - 0.3 * W2) / (0.2 * W2)) ** 2))
        speck = r.normal(0, 6, LX.shape)
        img = col * shade[:, :, None] + (255 * hl + speck)[:, :, None]
        stem = (LX - 0.1 * L2) ** 2 + (LY + 0.05 * W2) ** 2 < 9
        img[stem] = (20, 60, 60)
    elif shape == "carton":
        img = np.empty((h, w, 3), np.float32)
        img[:] = col * (0.92 + 0.05 * LX[:, :, None] / L2)
        for _ in range(int(r.integers(3, 8))):  # print: blocks and lines of "text"
            x0, y0 = r.uniform(-L2, L2 * 0.6), r.uniform(-W2, W2 * 0.6)
            bw, bh = r.uniform(8, 0.6 * obj.length), r.uniform(4, 0.5 * obj.width)
            blk = (LX > x0) & (LX < x0 + bw) & (LY > y0) & (LY < y0 + bh)
            pc = np.array([(30, 30, 30), (40, 40, 200), (200, 90, 20), (240, 240, 240), (20, 150, 200)][int(r.integers(5))], np.float32)
            if r.random() < 0.5:
                blk &= (np.mod(LY - y0, 4.0) < 1.6)
            img[blk] = pc
        edge = (np.abs(LX) > L2 - 2.5) | (np.abs(LY) > W2 - 2.5)
        img[edge] *= 0.7
        img[np.abs(LX - 0.3 * L2) < 0.6] *= 0.8  # fold
    elif shape in ("bag", "scrap"):
        img = np.empty((h, w, 3), np.float32)
        n = cv2.GaussianBlur(r.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 3.0 / s)
        n /= max(float(np.abs(n).max()), 1e-6)
        img[:] = col * (0.85 + 0.25 * n[:, :, None])
        for _ in range(int(r.integers(3, 9))):  # wrinkles / creases
            p0 = (int(r.uniform(0, w)), int(r.uniform(0, h)))
            p1 = (int(r.uniform(0, w)), int(r.uniform(0, h)))
            tmp = np.zeros((h, w), np.uint8)
            cv2.line(tmp, p0, p1, 255, max(1, int(1.2 / s)), cv2.LINE_AA)
            img += (tmp[:, :, None].astype(np.float32) / 255.0) * (40.0 if r.random() < 0.5 else -40.0)
        alpha = 0.8 if (shape == "bag" and obj.translucent) else 0.95
    elif shape == "leaf":
        img = np.empty((h, w, 3), np.float32)
        img[:] = col * (0.9 + 0.15 * np.cos(LY / W2 * 1.5))[:, :, None]
        vein = (np.abs(LY) < 0.7) | (np.abs(np.abs(LY) - 0.4 * np.abs(np.mod(LX, 18.0) - 9.0)) < 0.5)
        img[vein] *= 1.3
        alpha = 0.95
    else:
        n = cv2.GaussianBlur(r.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 4.0 / s)
        n /= max(float(np.abs(n).max()), 1e-6)
        img = col * (0.8 + 0.25 * n[:, :, None])
        edge = (np.abs(LX) > L2 - 2.0) | (np.abs(LY) > W2 - 2.0)
        img[edge] *= 0.75
    a = mask * alpha
    # soft contact shadow around the object
    shadow = cv2.GaussianBlur(mask, (0, 0), 2.5 / s) * (0.35 if obj.height > 8 else 0.15)
    a_tot = a + shadow * (1 - a)
    rgb = np.clip(img, 0, 255) * a[:, :, None]  # the shadow adds black: premultiplied colour 0
    out = np.empty((h, w, 4), np.uint8)
    out[:, :, :3] = np.clip(rgb, 0, 255).astype(np.uint8)
    out[:, :, 3] = np.clip(a_tot * 255, 0, 255).astype(np.uint8)
    return out


def board_colour(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grey level (0..1) and coverage of the printed board at board coordinates (mm)."""
    sheet = (np.abs(u - 90.0) <= 148.5) & (np.abs(v - 60.0) <= 105.0)
    val = np.full(u.shape, 0.93)
    inside = (u >= -20) & (u < 200) & (v >= -20) & (v < 140)
    black = ((np.floor(u / 20.0) + np.floor(v / 20.0)) % 2 == 0) & inside
    val[black] = 0.08
    for mx, my in ((-10.0, -10.0), (190.0, -10.0), (-10.0, 130.0), (190.0, 130.0)):
        dx, dy = u - mx, v - my
        d = np.hypot(dx, dy)
        ring = np.abs(d - 5.5) < 0.45
        cross = ((np.abs(dx) < 0.35) & (np.abs(dy) < 7.5)) | ((np.abs(dy) < 0.35) & (np.abs(dx) < 7.5))
        mk = (ring | cross) & inside
        val[mk] = 1.0 - val[mk] + 0.01
    return val, sheet.astype(np.float64)


def make_board_sprite(board: "Board", s: float, y_top: float, ss: int = 3) -> tuple[int, int, np.ndarray]:
    """The board on the belt grid: (absolute texture column, row, premultiplied BGRA patch)."""
    corners = np.array([[-58.5, -45.0], [238.5, -45.0], [-58.5, 165.0], [238.5, 165.0]])
    pw = board.to_world(corners, 0.0)  # belt coordinates (travel 0)
    c_lo = int(math.floor(pw[:, 0].min() / s)) - 2
    c_hi = int(math.ceil(pw[:, 0].max() / s)) + 2
    r_lo = int(math.floor((y_top - pw[:, 1].max()) / s)) - 2
    r_hi = int(math.ceil((y_top - pw[:, 1].min()) / s)) + 2
    cols = np.arange(c_lo, c_hi + 1)
    rows = np.arange(r_lo, r_hi + 1)
    acc = np.zeros((len(rows), len(cols)))
    cov = np.zeros_like(acc)
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    for oy in offs:
        for ox in offs:
            CX, RY = np.meshgrid((cols + ox) * s, y_top - (rows + oy) * s)
            u, v = board.from_world(CX, RY, 0.0)
            val, sheet = board_colour(u, v)
            acc += val * sheet
            cov += sheet
    n = ss * ss
    a = cov / n
    grey = acc / n  # premultiplied (val · coverage)
    out = np.empty((len(rows), len(cols), 4), np.uint8)
    paper = np.array([238.0, 242.0, 244.0])  # slightly warm white (BGR)
    for ch in range(3):
        out[:, :, ch] = np.clip(grey * paper[ch], 0, 255).astype(np.uint8)
    out[:, :, 3] = np.clip(a * 255, 0, 255).astype(np.uint8)
    return c_lo, r_lo, out
