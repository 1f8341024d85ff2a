import struct

import cv2
import numpy as np
import pytest

from cell.calib.board import BoardSpec, board_geometry, render_board, write_board


def _png_dpi(data: bytes) -> float:
    i = data.index(b"pHYs")
    ppx, _ppy, unit = struct.unpack(">IIB", data[i + 4:i + 13])
    assert unit == 1  # metres
    return ppx * 0.0254


def test_png_squares_are_20_mm_at_the_stored_dpi(tmp_path):
    p = write_board(tmp_path / "board.png", dpi=200)
    data = p.read_bytes()
    dpi = _png_dpi(data)
    assert dpi == pytest.approx(200, abs=0.1)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (round(210 / 25.4 * 200), round(297 / 25.4 * 200))  # A4 landscape
    ok, c = cv2.findChessboardCornersSB(img, (10, 7))
    assert ok
    g = c.reshape(7, 10, 2)
    step_x = np.abs(np.diff(g[:, :, 0], axis=1)).mean()
    step_y = np.abs(np.diff(g[:, :, 1], axis=0)).mean()
    mm_per_px = 25.4 / dpi
    assert step_x * mm_per_px == pytest.approx(20.0, rel=0.003)
    assert step_y * mm_per_px == pytest.approx(20.0, rel=0.003)
    # the whole span, 9 squares, is exact to a pixel
    assert (g[:, :, 0].max() - g[:, :, 0].min()) * mm_per_px == pytest.approx(180.0, abs=mm_per_px)


def test_markers_drawn_in_corner_squares():
    img = render_board(dpi=100).astype(float)
    k = 100 / 25.4
    from cell.calib.board import page_origin_mm

    ox, oy = page_origin_mm(BoardSpec())
    for mx, my, _ in BoardSpec().marker_points():
        x, y = int(round((ox + mx) * k)), int(round((oy + my) * k))
        patch = img[y - 8:y + 9, x - 8:x + 9]
        assert 30 < patch.mean() < 225  # mixed ink: a cross and circle on the square


def test_pdf_is_a4(tmp_path):
    p = write_board(tmp_path / "board.pdf", dpi=100)
    data = p.read_bytes()
    assert data.startswith(b"%PDF")
    import re

    box = re.search(rb"MediaBox \[ 0 0 ([0-9.]+) ([0-9.]+) \]", data)
    assert box, data[:400]
    assert float(box.group(1)) == pytest.approx(297 / 25.4 * 72, abs=0.01)  # A4 landscape in points
    assert float(box.group(2)) == pytest.approx(210 / 25.4 * 72, abs=0.01)


def test_bad_suffix(tmp_path):
    with pytest.raises(ValueError):
        write_board(tmp_path / "board.svg")


def test_geometry_for_others():
    g = board_geometry()
    assert g["inner_corners"].shape == (70, 3) and np.allclose(g["inner_corners"][9], [180, 0, 0])
    assert np.allclose(g["markers"], [[-10, -10, 0], [190, -10, 0], [-10, 130, 0], [190, 130, 0]])
    assert g["check_points"].shape == (12, 3) and np.allclose(g["check_points"][-1], [180, 120, 0])


def test_vector_page_scale(tmp_path):
    # the PDF's drawing code, rasterised through matplotlib at a known dpi
    from cell.calib.board import write_vector_page

    p = tmp_path / "vec.png"
    write_vector_page(p, BoardSpec(), dpi=150)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    assert abs(img.shape[0] - 210 / 25.4 * 150) < 1 and abs(img.shape[1] - 297 / 25.4 * 150) < 1
    ok, c = cv2.findChessboardCornersSB(img, (10, 7))
    assert ok
    g = c.reshape(7, 10, 2)
    span = (g[:, :, 0].max() - g[:, :, 0].min()) * 25.4 / 150
    assert span == pytest.approx(180.0, abs=0.3)
