"""Classical detector: segmentation, rotated-rect geometry, touching objects, features."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector
from cell.vision.detector import from_min_area_rect

BELT = (70, 72, 68)


def belt(noise: float = 3.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.empty((600, 800, 3), np.uint8)
    img[:] = BELT
    n = rng.normal(0, noise, (600, 800, 1))
    return np.clip(img + n, 0, 255).astype(np.uint8)


def rect(img, centre, size, angle, colour):
    pts = cv2.boxPoints((centre, size, angle))
    cv2.fillConvexPoly(img, np.round(pts).astype(np.int32), colour, cv2.LINE_AA)


def detector(**kw) -> ClassicalDetector:
    return ClassicalDetector(ClassicalConfig(model="none", **kw))


def test_rotated_rect_geometry():
    img = belt()
    rect(img, (300, 250), (160, 70), 30.0, (40, 170, 240))  # long edge at 30°
    dets = detector().detect(img)
    assert len(dets) == 1
    d = dets[0]
    assert (d.cx, d.cy) == pytest.approx((300, 250), abs=1.0)
    assert d.width_px == pytest.approx(70, abs=3) and d.length_px == pytest.approx(160, abs=3)
    # The short edge (grasp axis) is perpendicular to the long one: 30° + 90° → -60°.
    assert d.angle_deg == pytest.approx(-60.0, abs=2.0)
    assert d.label == "other"  # no model learnt


def test_min_area_rect_conventions():
    d = from_min_area_rect(((0.0, 0.0), (10.0, 40.0), 0.0), "x", 1.0, 0)
    assert d.angle_deg == 0.0 and d.width_px == 10.0  # short edge along u
    c = d.corners()
    assert np.ptp(c[:, 0]) == pytest.approx(10.0) and np.ptp(c[:, 1]) == pytest.approx(40.0)


def test_touching_objects_are_split_but_a_bottle_is_not():
    img = belt()
    # Two cans side by side at different angles, pressed together: a V-notch each side.
    rect(img, (200, 300), (70, 130), 15.0, (190, 190, 200))
    rect(img, (272, 300), (70, 130), -15.0, (40, 40, 190))
    # A bottle: body and a narrow neck (its shoulders are concave too).
    body = cv2.boxPoints(((550, 300), (150, 75), 0.0))
    neck = cv2.boxPoints(((650, 300), (50, 30), 0.0))
    for p in (body, neck):
        cv2.fillConvexPoly(img, np.round(p).astype(np.int32), (200, 170, 120), cv2.LINE_AA)
    dets = sorted(detector().detect(img), key=lambda d: d.cx)
    assert len(dets) == 3, [(round(d.cx), round(d.cy)) for d in dets]
    assert dets[0].cx == pytest.approx(200, abs=6) and dets[1].cx == pytest.approx(272, abs=6)
    assert dets[2].length_px == pytest.approx(200, abs=6)


def test_dark_object_on_belt_and_lighting_gradient():
    img = belt()
    # Lens shading: the corners are darker; the background model must not flag them.
    u, v = np.meshgrid(np.arange(800), np.arange(600))
    r2 = ((u - 400) ** 2 + (v - 300) ** 2) / (400**2 + 300**2)
    det = detector()
    frames = []
    for i in range(60):
        f = belt(seed=i)
        f = (f * (1 - 0.22 * r2)[:, :, None]).astype(np.uint8)
        x = 100 + 8 * i  # a dark bag moving along the belt
        cv2.ellipse(f, (x, 300), (60, 45), 0, 0, 360, (45, 45, 45), -1)
        frames.append(f)
        dets = det.detect(f)
    assert len(dets) == 1 and dets[0].cx == pytest.approx(100 + 8 * 59, abs=3)


def test_feature_model_fit_save_load(tmp_path):
    det = detector()
    X, Y = [], []
    for i in range(6):
        img = belt(seed=i)
        rect(img, (200 + 10 * i, 300), (60, 120), 10.0 * i, (40, 170, 240))
        cv2.circle(img, (550, 300 + 5 * i), 40, (30, 60, 220), -1)
        for c, f in det.extract(img):
            X.append(f)
            Y.append("carton" if cv2.contourArea(c) > 6000 else "fruit")
    det.fit(np.array(X), Y)
    path = tmp_path / "m.npz"
    det.save(path)
    det2 = ClassicalDetector(ClassicalConfig(model=str(path)))
    img = belt(seed=42)
    rect(img, (300, 200), (65, 125), 45.0, (40, 170, 240))
    cv2.circle(img, (600, 400), 38, (30, 60, 220), -1)
    got = sorted((round(d.cx), d.label) for d in det2.detect(img))
    assert [g[1] for g in got] == ["carton", "fruit"]
    assert all(d.confidence > 0.5 for d in det2.detect(img))


@pytest.mark.parametrize("envelope", [1, 0])
def test_sharp_static_edge_beside_the_belt_is_belt(envelope):
    """A bright rail with a sharp edge (blurred in the low-resolution belt model) must not
    be foreground, or it joins every object lying next to it into one blob."""
    det = detector(bg_envelope=envelope)
    dets = []
    for i in range(60):
        f = belt(seed=i)
        f[:, :101] = (170, 172, 168)  # the rail, its edge between two model cells
        y = 40 + 8 * i  # a can rolling down the belt 6 px from the rail
        if i >= 45:
            rect(f, (142, y), (70, 120), 0.0, (40, 40, 190))
        dets = det.detect(f)
    if envelope:
        assert len(dets) == 1, [d.box for d in dets]
        assert dets[0].cx == pytest.approx(142, abs=3)
        assert dets[0].width_px == pytest.approx(70, abs=4)
    else:  # the case the colour range exists for
        assert not any(d.width_px == pytest.approx(70, abs=4) for d in dets)


def _carton(img, c, ang, fold=False):
    rect(img, c, (190, 110), ang, (60, 60, 170))
    pts = cv2.boxPoints((c, (190, 110), ang))
    cv2.polylines(img, [np.round(pts).astype(np.int32)], True, (40, 40, 115), 3, cv2.LINE_AA)
    if fold:  # a dark crease across the carton, as a pile's outline would be
        a = np.radians(ang + 90)
        d = np.array([np.cos(a), np.sin(a)]) * 55
        p0, p1 = np.round(np.array(c) - d).astype(int), np.round(np.array(c) + d).astype(int)
        cv2.line(img, tuple(map(int, p0)), tuple(map(int, p1)), (30, 30, 90), 3, cv2.LINE_AA)


def _fruit(img, c, r=45):
    cv2.circle(img, c, r + 3, (20, 20, 20), -1, cv2.LINE_AA)  # its dark rim / contact shadow
    cv2.circle(img, c, r, (40, 200, 230), -1, cv2.LINE_AA)


def _pile_model(**kw) -> ClassicalDetector:
    # A toy model: its examples hardly vary, so feature distances are large; the novelty
    # threshold is scaled to it.
    det = detector(novel_dist=80.0, **kw)
    X, Y = [], []
    for i in range(8):
        img = belt(seed=i)
        _carton(img, (220 + 8 * i, 300), 12.0 * i)
        _fruit(img, (600, 200 + 20 * i), 42 + i)
        for c, f in det.extract(img):
            X.append(f)
            Y.append("carton" if cv2.contourArea(c) > 12000 else "fruit")
    det.fit(np.array(X), Y)
    return det


def test_a_fruit_lying_on_a_carton_is_two_objects():
    img = belt(seed=50)
    _carton(img, (350, 300), 20.0)
    _fruit(img, (420, 250), 45)
    got = sorted((d.label, round(d.cx), round(d.cy)) for d in _pile_model().detect(img))
    assert [g[0] for g in got] == ["carton", "fruit"], got
    assert got[1][1:] == pytest.approx((420, 250), abs=4)
    # Only blobs unlike every learnt example are taken apart.
    never = _pile_model(pile_split=False).detect(img)
    assert len(never) == 1


def test_one_object_cut_by_its_own_crease_stays_whole():
    img = belt(seed=51)
    _carton(img, (350, 300), 20.0, fold=True)
    det = _pile_model()
    img2 = img.copy()
    img2[:, :, 0] = np.clip(img2[:, :, 0].astype(int) + 60, 0, 255)  # unlike any example
    assert [d.label for d in det.detect(img)] == ["carton"]
    # Novel, and the crease cuts it in two, but both halves are of one class: one object.
    halves = det._pile_split(det._lab(img2), det.blobs(det.foreground(img2))[0])
    assert len(halves) == 2
    assert len(det.detect(img2)) == 1


def _shaded_fruit(img, c, r=45):
    """A fruit as the simulator draws one: a shaded sphere, no outline of its own."""
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    rr = ((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / float(r * r)
    inside = rr < 1.0
    shade = 0.55 + 0.45 * np.sqrt(np.clip(1.0 - rr, 0.0, 1.0))
    img[inside] = (np.array([40, 200, 230]) * shade[inside, None]).astype(np.uint8)


def test_a_round_object_on_a_pile_is_carved_out_whole():
    det = _pile_model()
    X, Y = list(det.X * det.sd + det.mu), [det.names[i] for i in det.y]
    for i in range(8):  # the model also knows shaded fruit on their own
        img = belt(seed=20 + i)
        _shaded_fruit(img, (600, 200 + 20 * i), 42 + i)
        for c, f in det.extract(img):
            X.append(f)
            Y.append("fruit")
    det.fit(np.array(X), Y)
    img = belt(seed=52)
    _carton(img, (350, 300), 20.0)
    _shaded_fruit(img, (430, 250), 45)
    got = sorted((d.label, round(d.cx), round(d.cy), round(d.width_px)) for d in det.detect(img))
    assert [g[0] for g in got] == ["carton", "fruit"], got
    assert got[1][1:3] == pytest.approx((430, 250), abs=3)
    assert got[1][3] == pytest.approx(90, abs=6)  # the whole fruit, not the piece a line cut


def _head_for(n_features: int, n_classes: int, favour: int, members: int = 2):
    """A head whose every member answers ``favour`` whatever the features (a bias only)."""
    from cell.vision.detect_classical import MlpHead

    h = 4
    b2 = np.zeros((members, n_classes), np.float32)
    b2[:, favour] = 10.0
    return MlpHead(w0=np.zeros((members, n_features, h), np.float32), b0=np.zeros((members, h), np.float32),
                   w1=np.zeros((members, h, h), np.float32), b1=np.zeros((members, h), np.float32),
                   w2=np.zeros((members, h, n_classes), np.float32), b2=b2)


def test_a_learnt_head_classifies_and_the_examples_still_measure_novelty(tmp_path):
    det = detector()
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 39)).astype(np.float32)
    X[20:] += 4.0  # fruit examples lie apart from the cartons
    det.fit(X, ["carton"] * 20 + ["fruit"] * 20)
    f = X[0]
    cid_knn, _, d_knn = det.classify_d(f)
    assert det.names[cid_knn] == "carton"
    other = det.names.index("fruit")
    det.set_head(_head_for(39, len(det.names), other))
    cid, conf, d = det.classify_d(f)
    assert det.names[cid] == "fruit" and conf > 0.99
    assert d == pytest.approx(d_knn)  # novelty is the distance to the examples, head or not
    far = X[:20].mean(axis=0) - 30.0  # unlike every example (a pile): the neighbours decide
    cid_far, _, d_far = det.classify_d(far)
    assert d_far > det.cfg.novel_dist and det.names[cid_far] != "fruit"
    path = tmp_path / "m.npz"
    det.save(path)
    det2 = ClassicalDetector(ClassicalConfig(model=str(path)))
    assert det2.head is not None and det2.names[det2.classify(f)[0]] == "fruit"
    det2.fit(X, ["carton"] * 40)  # new examples: the old head no longer fits them
    assert det2.head is None and det2.names[det2.classify(f)[0]] == "carton"


def test_a_head_of_the_wrong_shape_is_refused(tmp_path):
    det = detector()
    det.fit(np.random.default_rng(1).normal(size=(10, 39)).astype(np.float32), ["bag"] * 10)
    with pytest.raises(ValueError, match="classes"):
        det.set_head(_head_for(39, len(det.names) + 1, 0))
    det.head = _head_for(39, len(det.names) + 1, 0)  # a file written by a mismatched trainer
    path = tmp_path / "bad.npz"
    det.save(path)
    with pytest.raises(ValueError, match=r"bad.npz: head for 39 features.*--head-only"):
        ClassicalDetector(ClassicalConfig(model=str(path)))


def _training_tool():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "train_detector", Path(__file__).resolve().parents[2] / "tools" / "train_detector.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


@pytest.mark.parametrize("argv, says", [
    (["--head-only", "--no-head"], "give one of them"),
    (["--members", "0"], "at least 1 network"),
    (["--head-only", "--out", "{tmp}/none.npz"], "no model at {tmp}/none.npz"),
])
def test_the_training_tool_refuses_contradictory_options(tmp_path, capsys, argv, says):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    with pytest.raises(SystemExit) as e:
        _training_tool().main(["classical", *argv])
    assert e.value.code == 2 and says.replace("{tmp}", str(tmp_path)) in capsys.readouterr().err


def test_the_training_tool_learns_a_head_that_separates_the_examples(tmp_path):
    pytest.importorskip("torch")  # the offline training extra ('.[train]'); the cell needs only numpy
    tool = _training_tool()
    rng = np.random.default_rng(3)
    X = rng.normal(size=(200, 39)).astype(np.float32)
    y = np.r_[np.zeros(180, np.int64), np.ones(20, np.int64)]  # a rare second class
    X[180:, :5] += 3.0
    head = tool.train_head(X, y, n_classes=3, members=2, hidden=16, epochs=150)
    p = np.array([head.proba(x) for x in X])
    assert p.shape == (200, 3) and np.allclose(p.sum(axis=1), 1.0, atol=1e-5)
    assert (p.argmax(axis=1) == y).mean() >= 0.97
    assert p[180:, 1].mean() > 0.8  # the rare class is not outvoted


def _model_file(tmp_path, **change):
    det = detector()
    det.fit(np.random.default_rng(2).normal(size=(12, 39)).astype(np.float32), ["bag"] * 6 + ["carton"] * 6)
    det.set_head(_head_for(39, len(det.names), 0))
    path = tmp_path / "m.npz"
    det.save(path)
    z = dict(np.load(path))
    for k, v in change.items():
        if v is None:
            z.pop(k)
        else:
            z[k] = v
    np.savez(path, **z)
    return path


@pytest.mark.parametrize("change, says", [
    ({"X": None}, "missing X"),
    ({"head_b1": None}, "incomplete head (missing head_b1)"),
    ({"head_w1": np.zeros((2, 4, 5), np.float32)}, "head layer w1 has shape (2, 4, 5), expected (2, 4, 4)"),
    ({"y": np.full(12, 99)}, "labels and scales do not fit"),
    ({"mu": np.zeros(7, np.float32)}, "labels and scales do not fit"),
])
def test_a_damaged_model_file_is_named_with_what_is_wrong(tmp_path, change, says):
    path = _model_file(tmp_path, **change)
    with pytest.raises(ValueError) as e:
        ClassicalDetector(ClassicalConfig(model=str(path)))
    assert str(path) in str(e.value) and says in str(e.value) and "train_detector.py" in str(e.value)


@pytest.mark.parametrize("content", [b"not a model\n", b"", b"PK\x03\x04 truncated"])
def test_a_file_that_is_no_model_at_all_is_a_named_error(tmp_path, content):
    path = tmp_path / "junk.npz"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r"junk.npz: not a classical feature model .*retrain it"):
        ClassicalDetector(ClassicalConfig(model=str(path)))
    with pytest.raises(ValueError, match="not a classical feature model"):
        ClassicalDetector(ClassicalConfig(model=str(tmp_path / "absent.npz")))
