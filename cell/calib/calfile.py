"""The calibration file: result, raw inputs, residuals, method, date, version.

YAML (``.yaml``/``.yml``) or JSON (``.json``) by suffix.  Written atomically (temp file, fsync,
rename) with the previous version kept as ``<name>.prev``; loading validates version, shapes,
finiteness and orthonormality and says which key is wrong.  The cell must refuse to run when
:func:`load_calibration` raises.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cell.calib.camera import CameraModel
from cell.calib.solve import CalibResult, TouchResidual
from cell.core.fileio import write_text_atomic

FORMAT = "cell-hece-ic-calibration"
VERSION = 1
ORTHO_TOL = 1e-6


class CalibFileError(ValueError):
    """The calibration file is missing, unreadable or invalid; the message names file and key."""


@dataclass
class CalibFile:
    result: CalibResult
    camera: CameraModel | None = None
    created_utc: str = ""
    software: str = ""
    inputs: dict[str, Any] = field(default_factory=dict)
    validation: dict[str, Any] | None = None
    encoder_wrap: float | None = None
    path: str = ""
    # the second robot along the line and the ones after it: (name, its own touch solve); the
    # camera, the belt direction and Ke are the line's, each robot has its T_B^R, L1 and L2
    others: tuple[tuple[str, CalibResult], ...] = ()

    def results(self) -> tuple[CalibResult, ...]:
        """Every robot's result, upstream first."""
        return (self.result, *(r for _, r in self.others))


def _software() -> str:
    try:
        from importlib.metadata import version

        return f"cell {version('cell')}"
    except Exception:  # noqa: BLE001 — not installed as a distribution (source tree)
        return "cell (source tree)"


def _result_dict(r: CalibResult, wrap: float | None) -> dict[str, Any]:
    return {"T_BR": r.T_BR.tolist(), "T_UR": r.T_UR.tolist(), "theta_deg": math.degrees(r.theta),
            "Ke": r.Ke, "L1": r.L1, "L2": r.L2, "e0": r.e0, "e1": r.e1, "e2": r.e2, "encoder_wrap": wrap}


def to_dict(cf: CalibFile) -> dict[str, Any]:
    r = cf.result
    d = {
        "format": FORMAT,
        "version": VERSION,
        "created_utc": cf.created_utc or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "software": cf.software or _software(),
        "method": r.method,
        "result": _result_dict(r, cf.encoder_wrap),
        "camera": cf.camera.to_dict() if cf.camera else None,
        "residuals": [asdict(x) for x in r.residuals],
        "warnings": list(r.warnings),
        "validation": cf.validation,
        "inputs": cf.inputs,
    }
    if cf.others:
        d["robots"] = [{"name": name, "method": o.method, "result": _result_dict(o, cf.encoder_wrap),
                        "residuals": [asdict(x) for x in o.residuals], "warnings": list(o.warnings)}
                       for name, o in cf.others]
    return d


def write_calibration(path: str | Path, cf: CalibFile) -> Path:
    """Atomically write ``cf``; an existing file is kept as ``<path>.prev``."""
    path = Path(path)
    d = to_dict(cf)
    text = json.dumps(d, indent=2) if path.suffix.lower() == ".json" else \
        yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=120)
    return write_text_atomic(path, text, keep_prev=True)


def _matrix(src: str, d: dict[str, Any], key: str, shape: tuple[int, ...]) -> np.ndarray:
    if key not in d:
        raise CalibFileError(f"{src}: {key}: missing")
    try:
        a = np.array(d[key], dtype=float)
    except (TypeError, ValueError):
        raise CalibFileError(f"{src}: {key}: must be numbers of shape {shape}") from None
    if a.shape != shape:
        raise CalibFileError(f"{src}: {key}: must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise CalibFileError(f"{src}: {key}: contains a non-finite value")
    return a


def _vector(src: str, d: dict[str, Any], key: str, lengths: tuple[int, ...]) -> np.ndarray:
    """A flat list of finite numbers whose length is one of ``lengths``."""
    v = d.get(key)
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.ndim != 1 or len(a) not in lengths or not np.all(np.isfinite(a)):
        raise CalibFileError(f"{src}: {key}: must be a list of {', '.join(map(str, lengths[:-1]))} or "
                             f"{lengths[-1]} finite numbers, got {v!r:.60}")
    return a


def _list(src: str, d: dict[str, Any], key: str) -> list[Any]:
    v = d.get(key)
    if v is None:
        return []
    if not isinstance(v, list):
        raise CalibFileError(f"{src}: {key}: must be a list, got {v!r:.60}")
    return v


def _mapping(src: str, d: dict[str, Any], key: str) -> dict[str, Any]:
    v = d.get(key)
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise CalibFileError(f"{src}: {key}: must be a mapping, got {v!r:.60}")
    return v


def _rotation(src: str, key: str, R: np.ndarray) -> None:
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ORTHO_TOL:
        raise CalibFileError(f"{src}: {key}: rotation part is not orthonormal (|R^T R - I| = {err:.2e})")
    if np.linalg.det(R) < 0:
        raise CalibFileError(f"{src}: {key}: rotation part is a reflection (det < 0)")


def _rigid(src: str, d: dict[str, Any], key: str) -> np.ndarray:
    T = _matrix(src, d, key, (4, 4))
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-12):
        raise CalibFileError(f"{src}: {key}: last row must be [0, 0, 0, 1]")
    _rotation(src, key, T[:3, :3])
    return T


def _number(src: str, d: dict[str, Any], key: str, *, positive: bool = False, nonzero: bool = False) -> float:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CalibFileError(f"{src}: {key}: must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise CalibFileError(f"{src}: {key}: must be > 0, got {v}")
    if nonzero and v == 0:
        raise CalibFileError(f"{src}: {key}: must not be 0")
    return float(v)


def from_dict(d: Any, src: str = "(calibration)") -> CalibFile:
    if not isinstance(d, dict):
        raise CalibFileError(f"{src}: not a calibration file (top level must be a mapping)")
    if d.get("format") != FORMAT:
        raise CalibFileError(f"{src}: format: expected {FORMAT!r}, got {d.get('format')!r}")
    ver = d.get("version")
    if not isinstance(ver, int) or isinstance(ver, bool):
        raise CalibFileError(f"{src}: version: must be an integer, got {ver!r}")
    if ver > VERSION:
        raise CalibFileError(f"{src}: version: {ver} was written by a newer cell (this one reads <= {VERSION})")
    if ver < 1:
        raise CalibFileError(f"{src}: version: {ver} is not a valid version")
    result, wrap = _result_from(d, src)
    others = []
    for i, o in enumerate(_list(src, d, "robots")):
        osrc = f"{src}: robots[{i}]"
        if not isinstance(o, dict) or not isinstance(o.get("name"), str) or not o["name"]:
            raise CalibFileError(f"{osrc}: must be a mapping with the robot's name and its result")
        others.append((o["name"], _result_from(o, osrc)[0]))
    cam = None
    cd = d.get("camera")
    if cd is not None:
        cs = f"{src}: camera"
        if not isinstance(cd, dict):
            raise CalibFileError(f"{cs}: must be a mapping")
        K = _matrix(cs, cd, "K", (3, 3))
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
            raise CalibFileError(f"{cs}: K: not a camera matrix (fx, fy > 0, last row [0, 0, 1])")
        dist = _vector(cs, cd, "dist", (4, 5, 8, 12, 14))  # OpenCV's distortion models
        R = _matrix(cs, cd, "R_board", (3, 3))
        _rotation(cs, "R_board", R)
        t = _matrix(cs, cd, "t_board_mm", (3,))
        size = cd.get("image_size")
        if not (isinstance(size, list) and len(size) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
            raise CalibFileError(f"{cs}: image_size: must be [width, height] in pixels, got {size!r}")
        rms = _number(cs, cd, "rms_px") if cd.get("rms_px") is not None else 0.0
        cam = CameraModel(K, dist, (size[0], size[1]), R, t, rms)
    return CalibFile(result, cam, str(d.get("created_utc", "")), str(d.get("software", "")),
                     _mapping(src, d, "inputs"), _mapping(src, d, "validation") or None, wrap, src, tuple(others))


def _result_from(d: dict[str, Any], src: str) -> tuple[CalibResult, float | None]:
    """One robot's touch solve (``result``, ``method``, ``residuals``, ``warnings`` of ``d``)."""
    res = d.get("result")
    if not isinstance(res, dict):
        raise CalibFileError(f"{src}: result: missing or not a mapping")
    rs = f"{src}: result"
    T_BR = _rigid(rs, res, "T_BR")
    T_UR = _rigid(rs, res, "T_UR")
    theta = math.radians(_number(rs, res, "theta_deg"))
    Ke = _number(rs, res, "Ke", nonzero=True)
    L1 = _number(rs, res, "L1", positive=True)
    L2 = _number(rs, res, "L2", positive=True)
    e0, e1, e2 = (_number(rs, res, k) for k in ("e0", "e1", "e2"))
    wrap = res.get("encoder_wrap")
    if wrap is not None:
        wrap = _number(rs, res, "encoder_wrap", positive=True)
    method = d.get("method")
    if method not in ("paper", "joint"):
        raise CalibFileError(f"{src}: method: must be paper or joint, got {method!r}")
    residuals = []
    for i, r in enumerate(_list(src, d, "residuals")):
        try:
            residuals.append(TouchResidual(str(r["name"]), str(r["stage"]), tuple(r["board_xy"]),
                                           tuple(r["vector_mm"]), float(r["norm_mm"])))
        except (KeyError, TypeError, ValueError):
            raise CalibFileError(f"{src}: residuals[{i}]: malformed entry (needs name, stage, board_xy, "
                                 "vector_mm, norm_mm)") from None
    warnings = _list(src, d, "warnings")
    return CalibResult(method, T_BR, T_UR, theta, Ke, L1, L2, e0, e1, e2, residuals,
                       [str(w) for w in warnings]), wrap


def _syntax(exc: Exception) -> str:
    """Where and what, on one line, for a JSON or YAML syntax error."""
    if isinstance(exc, json.JSONDecodeError):
        return f"line {exc.lineno}, column {exc.colno}: {exc.msg}"
    if isinstance(exc, yaml.MarkedYAMLError) and exc.problem_mark is not None:
        return f"line {exc.problem_mark.line + 1}, column {exc.problem_mark.column + 1}: {exc.problem}"
    if isinstance(exc, yaml.reader.ReaderError):
        return f"character #x{exc.character:04x} at offset {exc.position} is not allowed (a binary or damaged file?)"
    return "nested too deeply" if isinstance(exc, RecursionError) else str(exc).replace("\n", " ")


def load_calibration(path: str | Path) -> CalibFile:
    """Read and validate a calibration file; raises CalibFileError with a clear reason and what to do."""
    path = Path(path)
    prev = path.with_name(path.name + ".prev")
    redo = "recalibrate (`cell calibrate solve TOUCHES.yaml --camera CAMERA.yaml --write`)" + \
        (f" or put back the previous calibration {prev}" if prev.exists() else "")
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise CalibFileError(f"{path}: no calibration file — run `cell calibrate solve ... --write` first") from None
    except OSError as exc:
        raise CalibFileError(f"{path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise CalibFileError(f"{path}: not a calibration file: byte {exc.start} is not UTF-8 text (a binary or "
                             f"damaged file?); {redo}") from None
    if not text.strip():
        raise CalibFileError(f"{path}: the calibration file is empty; {redo}")
    kind = "JSON" if path.suffix.lower() == ".json" else "YAML"
    try:
        d = json.loads(text) if kind == "JSON" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError, ValueError, RecursionError) as exc:
        # ValueError: a YAML value its own tag cannot hold (``!!int abc``)
        raise CalibFileError(f"{path}: not valid {kind}: {_syntax(exc)}; {redo}") from None
    try:
        return from_dict(d, str(path))
    except CalibFileError as exc:
        raise CalibFileError(f"{exc}; {redo}") from None
