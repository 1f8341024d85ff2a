"""Scenarios: what the simulated plant looks like and how it deviates from the drawings.

A scenario file (``cell/sim/scenarios/NAME.yaml``) names the feed (rounds of N objects like the
paper's trials, or a continuous random feed), the category mix, distractors, belt speed, camera
settings and the *truth perturbations*: how far the true camera, robot, belt and encoder are from
the nominal reference cell.  The controller is given only nominal values (``cell.yaml``) and must
calibrate; the truth is read by the simulator and by benchmarks only.

Frames (all mm, degrees; right-handed unless stated)
----------------------------------------------------
``S`` – the *cell structure* frame (nominal belt frame): origin on the belt surface on the belt
    centre line below the nominal camera, x downstream along the nominal belt direction, y to the
    left of the motion seen from above, z up.
``W`` – the simulator's *world* frame = the **true** belt frame: same origin as S, rotated about z
    by the true belt heading error ``belt.direction_deg`` (x is exactly the true belt motion).
    Objects ride the belt: an object's world x grows by the belt travel.
``R`` – the robot frame (what the robot's TCP server speaks).  Nominally ``p_R = Rz(-60°) p_S +
    (-530.54, 1038.93, -967)``: the reference server's frame rule rotates targets by -30° into the
    cell-frame axes (x', y'); the belt runs along -y' with its centre line at x' = +60, so the
    four bins of hardware.md (all at x' ≈ -360) stand in a row beside the belt, and the belt surface
    is at z_R = -967 (just above the server's -970 refusal plane).  S point (1165, 0, 0) is the
    centre of the robot's frame (x', y') = (60, 0).
``C`` – the camera frame (OpenCV): x along image u, y along image v, z the optical axis.  Nominally
    0.8 m above the S origin looking straight down, u downstream (+x_S), v towards -y_S.
``Board`` – the calibration board's frame: origin at the first inner corner, x along the 10 inner
    corners (i), y along the 7 (j), z *into* the belt (so x→y turns clockwise seen from above, like
    image u→v); markers 1..4 at (-10,-10), (190,-10), (-10,130), (190,130).

Reference lines: the board is photographed around x_S = 0; the upstream line is x_S ≈ 790
(y' = +375 in the robot's frame), the downstream line x_S ≈ 1540 (y' = -375).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cell.config.dsl import ConfigError, Problem, Problems, Section, open_file

SCENARIO_DIR = Path(__file__).parent / "scenarios"

LABELS = ("plastic_bottle", "glass_bottle", "metal_can", "carton", "bag", "fruit", "other")
DISTRACTORS = ("leaf", "scrap")

# The paper's Table V mix (paper 7 %, plastic 53 %, metal 13 %, fruit 13 %, other 15 %) on our
# labels: plastic = bottles + bags, paper = cartons, other = glass bottles + everything else.
PAPER_MIX = {"plastic_bottle": 43.0, "bag": 10.0, "carton": 7.0, "metal_can": 13.0,
             "fruit": 13.0, "glass_bottle": 6.0, "other": 8.0}


def rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def homogeneous(R: np.ndarray, t: np.ndarray | tuple[float, ...]) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(t, dtype=float)
    return M


# -- nominal reference cell -----------------------------------------------------------------
NOMINAL_ROBOT_YAW_DEG = -60.0
NOMINAL_ROBOT_T = (-530.5375, 1038.9290, -967.0)  # S (1165, 0, 0) -> R (51.96, 30, -967)
NOMINAL_COUNTS_PER_MM = 1024.0 / 200.0  # 1024 counts per 200 mm wheel turn
UPSTREAM_LINE_X_S = 790.0  # the operator's marks on the structure (hardware.md L1, L1 + L2)
DOWNSTREAM_LINE_X_S = 1540.0
BINS_R = ((-473.0, 96.0, -810.0), (-344.0, -107.0, -810.0), (-236.0, -310.0, -810.0),
          (-131.0, -485.0, -810.0))


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera with OpenCV distortion (k1, k2, p1, p2, k3) and its timing."""

    width: int = 800
    height: int = 600
    fps: float = 15.0
    fx: float = 900.0
    fy: float = 900.0
    cx: float = 400.0
    cy: float = 300.0
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    R_cw: np.ndarray = field(default_factory=lambda: np.diag([1.0, -1.0, -1.0]))  # world→camera
    centre_w: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 800.0]))
    exposure_ms: float = 3.0
    latency_ms: float = 60.0
    jitter_ms: float = 5.0
    noise_sigma: float = 2.0  # grey levels
    texture_mm_per_px: float = 0.5
    # rotation of the camera about its optical axis on its mount: 0 = image u downstream,
    # 90 = u across the belt (the long side of the image spans the belt's width)
    mount_deg: float = 0.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def rvec_tvec(self) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV extrinsics of the world (belt) frame: x_c = R_cw x_w + t."""
        import cv2
        rvec, _ = cv2.Rodrigues(self.R_cw)
        return rvec.reshape(3), -self.R_cw @ self.centre_w


@dataclass(frozen=True)
class Geometry:
    """Where everything is (true or nominal), all relative to the world frame W."""

    T_wr: np.ndarray  # 4x4, world (belt) point -> robot frame
    camera: CameraSpec
    counts_per_mm: float  # encoder counts per mm of belt travel
    belt_width_mm: float = 600.0
    belt_start_x: float = -600.0  # objects enter here (upstream of the camera view)
    belt_end_x: float = 2000.0  # and leave the belt here
    bins_r: tuple[tuple[float, float, float], ...] = BINS_R
    bin_radius_mm: float = 80.0

    @property
    def T_rw(self) -> np.ndarray:
        R = self.T_wr[:3, :3]
        return homogeneous(R.T, -R.T @ self.T_wr[:3, 3])

    def belt_z_r(self, x_w: float = 1165.0, y_w: float = 0.0) -> float:
        """Robot-frame z of the belt surface at a world point (the belt may be tilted)."""
        return float((self.T_wr @ np.array([x_w, y_w, 0.0, 1.0]))[2])

    def to_robot(self, p_w: np.ndarray) -> np.ndarray:
        p = np.asarray(p_w, dtype=float)
        return p @ self.T_wr[:3, :3].T + self.T_wr[:3, 3]

    def to_world(self, p_r: np.ndarray) -> np.ndarray:
        p = np.asarray(p_r, dtype=float)
        R = self.T_wr[:3, :3]
        return (p - self.T_wr[:3, 3]) @ R

    @property
    def ke_mm_per_count(self) -> float:
        return 1.0 / self.counts_per_mm


@dataclass(frozen=True)
class Perturbation:
    """True minus nominal, as set by the scenario."""

    cam_position_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cam_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # about camera x, y, z
    cam_focal_pct: float = 0.0
    cam_principal_px: tuple[float, float] = (0.0, 0.0)
    cam_distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    robot_position_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    robot_yaw_deg: float = 0.0
    belt_tilt_deg: tuple[float, float] = (0.0, 0.0)  # belt plane about S x, S y
    belt_direction_deg: float = 0.0
    encoder_pct: float = 0.0
    drive_speed_pct: float = 0.0  # the drive's true mm/s per % setpoint vs nominal (500 mm/s at 100 %)


def build_geometry(camera: CameraSpec, p: Perturbation, belt_width_mm: float = 600.0,
                   bin_radius_mm: float = 80.0) -> Geometry:
    """The true geometry: the nominal reference cell moved by the perturbation ``p``."""
    # S -> W: the belt runs at direction_deg in S, so W = S rotated by that angle.
    R_ws = rot_z(-p.belt_direction_deg)
    R_sw = R_ws.T
    # belt tilt: the belt plane (z_w = 0) is tilted relative to the structure
    R_tilt = rot_x(p.belt_tilt_deg[0]) @ rot_y(p.belt_tilt_deg[1])
    R_rs = rot_z(NOMINAL_ROBOT_YAW_DEG + p.robot_yaw_deg)
    t_rs = np.array(NOMINAL_ROBOT_T) + np.array(p.robot_position_mm)
    # world point -> S (rotate by heading and tilt about the S origin) -> robot
    R_wr = R_rs @ R_tilt @ R_sw
    T_wr = homogeneous(R_wr, t_rs)
    # camera: nominal pose in S, perturbed in its own frame, expressed in W
    R_cs_nom = rot_z(camera.mount_deg) @ np.diag([1.0, -1.0, -1.0])
    c_s = np.array([0.0, 0.0, 800.0]) + np.array(p.cam_position_mm)
    rx, ry, rz = p.cam_rotation_deg
    R_cs = rot_x(rx) @ rot_y(ry) @ rot_z(rz) @ R_cs_nom
    R_cw = R_cs @ R_tilt @ R_sw
    centre_w = (R_tilt @ R_sw).T @ c_s
    f = 1.0 + p.cam_focal_pct / 100.0
    cam = replace(camera, fx=camera.fx * f, fy=camera.fy * f,
                  cx=camera.cx + p.cam_principal_px[0], cy=camera.cy + p.cam_principal_px[1],
                  dist=tuple(p.cam_distortion), R_cw=R_cw, centre_w=centre_w)
    return Geometry(T_wr=T_wr, camera=cam,
                    counts_per_mm=NOMINAL_COUNTS_PER_MM * (1.0 + p.encoder_pct / 100.0),
                    belt_width_mm=belt_width_mm, bin_radius_mm=bin_radius_mm)


# -- robots further down the belt ---------------------------------------------------------------
# Robot k >= 1 stands k times this far from where its offset says (a fixed installation error, so
# runs repeat): its own calibration, not robot 0's, must find it.
EXTRA_ROBOT_POSITION_ERROR_MM = (1.5, -2.0, 0.8)
EXTRA_ROBOT_YAW_ERROR_DEG = 0.2


def robot_geometry(g: Geometry, k: int, offset_mm: float, installation_error: bool = True) -> Geometry:
    """Robot ``k``'s geometry, given robot 0's ``g``: the robot stands ``offset_mm`` further
    downstream along world x (the true belt motion), ``T_wr_k = T_wr_0 @ translation(-offset, 0,
    0)``, and for k >= 1 (with ``installation_error``) off by k times the fixed error, applied
    like ``Perturbation.robot_position_mm`` / ``robot_yaw_deg`` in :func:`build_geometry` (yaw
    about its own structure's origin, position added in the robot frame).  Its bins keep their
    coordinates in its own frame (``bins_r``): they moved downstream with it."""
    if k == 0 and offset_mm == 0.0:
        return g
    R, t = g.T_wr[:3, :3], g.T_wr[:3, 3]
    if installation_error and k > 0:
        R = rot_z(EXTRA_ROBOT_YAW_ERROR_DEG * k) @ R
        t = t + k * np.array(EXTRA_ROBOT_POSITION_ERROR_MM)
    return replace(g, T_wr=homogeneous(R, t - R @ np.array([offset_mm, 0.0, 0.0])))


def belt_for_robots(g: Geometry, offsets: tuple[float, ...]) -> Geometry:
    """``g`` with the belt long enough for robots at ``offsets`` (mm downstream of robot 0): it
    ends as far past the last robot's downstream line as it does past robot 0's."""
    last = max(offsets, default=0.0)
    return g if last <= 0.0 else replace(g, belt_end_x=g.belt_end_x + last)


@dataclass(frozen=True)
class Feed:
    kind: str = "rounds"  # rounds | continuous
    rounds: int = 10
    per_round: int = 10
    round_length_mm: float = 1400.0  # belt length one round is scattered over
    round_gap_mm: float = 600.0  # empty belt between rounds
    rate_per_s: float = 2.0  # continuous feed
    duration_s: float = 0.0  # continuous: 0 = forever
    touching: float = 0.10  # probability an object is placed touching a neighbour
    overlapping: float = 0.03  # probability it is placed partly on top of one
    lane_margin_mm: float = 10.0  # keep each object's footprint this far inside the belt edges


@dataclass(frozen=True)
class Scenario:
    name: str
    file: str
    seed: int
    belt_speed_mm_s: float
    feed: Feed
    mix: dict[str, float]
    distractors_per_m: float  # leaves/scraps per metre of belt
    clutter: float  # 0 = clean belt, 1 = heavily stained/cluttered belt texture
    camera: CameraSpec  # nominal camera
    perturbation: Perturbation
    belt_width_mm: float = 600.0
    bin_radius_mm: float = 80.0
    cup_leak: float = 0.0  # 0 = good cup; 0.5 = reaches half the vacuum
    wrong_tool_success: float = 0.25  # chance a grasp with the wrong tool still holds
    touch_noise: str = "middle"  # paper Table II level for calibration touches

    @property
    def truth(self) -> Geometry:
        return build_geometry(self.camera, self.perturbation, self.belt_width_mm, self.bin_radius_mm)

    @property
    def nominal(self) -> Geometry:
        return build_geometry(self.camera, Perturbation(), self.belt_width_mm, self.bin_radius_mm)


def _vec(sec: Section, key: str, n: int, default: tuple[float, ...], limit: float, unit: str) -> tuple:
    vals = sec.getlist(key, default, of=float, length=n)
    if len(vals) != n:
        return default
    for v in vals:
        if abs(v) > limit:
            sec.error(key, f"each item must be within ±{limit:g} {unit}, got {v:g}")
            return default
    return tuple(vals)


def load(path: Path | str, problems: Problems | None = None) -> Scenario:
    """Read and validate a scenario file; raises ConfigError listing file:line:col problems."""
    own = problems is None
    problems = problems or Problems()
    path = Path(path)
    top = open_file(path, problems)
    if not top.valid and own:
        problems.raise_if_any()  # unreadable or not YAML: nothing else to say about it
    name = top.getstr("name", path.stem)
    seed = top.getint("seed", 1, minval=0)
    speed = top.getfloat("belt_speed_mm_s", 104.0, above=0, maxval=600, unit="mm/s")
    width = top.getfloat("belt_width_mm", 600.0, minval=200, maxval=2000, unit="mm")

    fs = top.getsection("feed")
    kind = fs.getchoice("kind", ("rounds", "continuous"), "rounds")
    feed = Feed(
        kind=kind,
        rounds=fs.getint("rounds", 10, minval=1, maxval=100000),
        per_round=fs.getint("per_round", 10, minval=1, maxval=100),
        round_length_mm=fs.getfloat("round_length_mm", 1400.0, minval=100, maxval=20000, unit="mm"),
        round_gap_mm=fs.getfloat("round_gap_mm", 600.0, minval=0, maxval=20000, unit="mm"),
        rate_per_s=fs.getfloat("rate_per_s", 2.0, above=0, maxval=50, unit="objects/s"),
        duration_s=fs.getfloat("duration_s", 0.0, minval=0, unit="s"),
        touching=fs.getfloat("touching", 0.10, minval=0, maxval=1),
        overlapping=fs.getfloat("overlapping", 0.03, minval=0, maxval=1),
        lane_margin_mm=fs.getfloat("lane_margin_mm", 10.0, minval=0, maxval=width / 2, unit="mm"),
    )
    fs.finish()

    mix: dict[str, float] = {}
    if top.has("mix"):
        ms = top.getsection("mix")
        for label in LABELS:
            if ms.has(label):
                mix[label] = ms.getfloat(label, 0.0, minval=0, maxval=100, unit="%")
        ms.finish()
        if mix and sum(mix.values()) <= 0:
            top.error("mix", "the category shares must not all be zero")
    else:
        mix = dict(PAPER_MIX)
    distractors = top.getfloat("distractors_per_m", 0.0, minval=0, maxval=100, unit="per m")
    clutter = top.getfloat("clutter", 0.0, minval=0, maxval=1)

    cs = top.getsection("camera", required=False)
    res = cs.getlist("resolution", (800, 600), of=int, length=2)
    if len(res) == 2 and not (64 <= res[0] <= 4096 and 64 <= res[1] <= 4096):
        cs.error("resolution", f"width and height must be within 64..4096 px, got {list(res)}")
        res = (800, 600)
    if len(res) != 2:
        res = (800, 600)
    scale = res[0] / 800.0
    focal = cs.getfloat("focal_px", 900.0 * scale, above=10, maxval=20000, unit="px")
    camera = CameraSpec(
        width=res[0], height=res[1],
        fps=cs.getfloat("fps", 15.0, above=0, maxval=240, unit="fps"),
        fx=focal, fy=focal, cx=res[0] / 2.0, cy=res[1] / 2.0,
        exposure_ms=cs.getfloat("exposure_ms", 3.0, minval=0, maxval=100, unit="ms"),
        latency_ms=cs.getfloat("latency_ms", 60.0, minval=0, maxval=2000, unit="ms"),
        jitter_ms=cs.getfloat("jitter_ms", 5.0, minval=0, maxval=500, unit="ms"),
        noise_sigma=cs.getfloat("noise_sigma", 2.0, minval=0, maxval=50, unit="grey levels"),
        texture_mm_per_px=cs.getfloat("texture_mm_per_px", 0.5, minval=0.1, maxval=2, unit="mm/px"),
        mount_deg=cs.getfloat("mount_deg", 0.0, minval=-180, maxval=180, unit="deg"),
    )
    cs.finish()

    ts = top.getsection("truth", required=False)
    c = ts.getsection("camera", required=False)
    r = ts.getsection("robot", required=False)
    b = ts.getsection("belt", required=False)
    pert = Perturbation(
        cam_position_mm=_vec(c, "position_mm", 3, (0.0, 0.0, 0.0), 100, "mm"),
        cam_rotation_deg=_vec(c, "rotation_deg", 3, (0.0, 0.0, 0.0), 10, "deg"),
        cam_focal_pct=c.getfloat("focal_pct", 0.0, minval=-20, maxval=20, unit="%"),
        cam_principal_px=_vec(c, "principal_px", 2, (0.0, 0.0), 100, "px"),
        cam_distortion=_vec(c, "distortion", 5, (0.0,) * 5, 1.0, ""),
        robot_position_mm=_vec(r, "position_mm", 3, (0.0, 0.0, 0.0), 50, "mm"),
        robot_yaw_deg=r.getfloat("yaw_deg", 0.0, minval=-10, maxval=10, unit="deg"),
        belt_tilt_deg=_vec(b, "tilt_deg", 2, (0.0, 0.0), 2, "deg"),
        belt_direction_deg=b.getfloat("direction_deg", 0.0, minval=-10, maxval=10, unit="deg"),
        encoder_pct=b.getfloat("encoder_pct", 0.0, minval=-10, maxval=10, unit="%"),
        drive_speed_pct=b.getfloat("drive_speed_pct", 0.0, minval=-20, maxval=20, unit="%"),
    )
    for s in (c, r, b, ts):
        s.finish()

    ks = top.getsection("tools", required=False)
    bin_radius = ks.getfloat("bin_radius_mm", 80.0, above=10, maxval=500, unit="mm")
    cup_leak = ks.getfloat("cup_leak", 0.0, minval=0, maxval=1)
    wrong = ks.getfloat("wrong_tool_success", 0.25, minval=0, maxval=1)
    touch = ks.getchoice("touch_noise", tuple(TOUCH_LEVELS), "middle")
    ks.finish()
    top.finish()
    if own:
        problems.raise_if_any()
    return Scenario(name=name, file=str(path), seed=seed, belt_speed_mm_s=speed, feed=feed,
                    mix=mix, distractors_per_m=distractors, clutter=clutter, camera=camera,
                    perturbation=pert, belt_width_mm=width, bin_radius_mm=bin_radius,
                    cup_leak=cup_leak, wrong_tool_success=wrong, touch_noise=touch)


def available() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def by_name(name: str) -> Scenario:
    """A packaged scenario by name, or a path to a scenario file."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml") and p.exists():
        return load(p)
    f = SCENARIO_DIR / f"{name}.yaml"
    if not f.exists():
        raise FileNotFoundError(f"no scenario {name!r}; known: {', '.join(available())}")
    return load(f)


# -- calibration touches ----------------------------------------------------------------------
# Paper Table II: human alignment noise of a jogged touch, truncated normal per axis (mm).
TOUCH_LEVELS = {"none": (0.0, 0.0), "very_low": (0.1, 0.2), "low": (0.15, 0.3),
                "middle": (0.2, 0.4), "high": (0.25, 0.5), "very_high": (0.3, 0.6)}


def touch_noise(rng: np.random.Generator, level: str | tuple[float, float] = "middle") -> np.ndarray:
    """One touch's (dx, dy, dz) alignment error: N(0, σ) clipped to ±limit (paper eq. 23).

    ``level`` is a Table II name or an explicit ``(sigma, limit)``.  The paper clips
    (``c(n, -l, l)``), so values beyond the limit sit *at* the limit, as it printed.
    """
    sigma, limit = TOUCH_LEVELS[level] if isinstance(level, str) else level
    if sigma <= 0:
        return np.zeros(3)
    return np.clip(rng.normal(0.0, sigma, 3), -limit, limit)


def load_scenario(name: str) -> Scenario:
    """A packaged scenario by name or a scenario file; an unknown name is a named error."""
    try:
        return by_name(name)
    except FileNotFoundError as exc:
        raise ConfigError([Problem(name, 1, 1, "--scenario", str(exc))]) from None
