"""The outer top / bottom edge search (MouthDetector._edges) on synthetic profiles with exact truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from server.tracking.mouth import MouthDetector

U = 100.0  # face width in work px: EDGE_REACH * U = 5 rows, INTERIOR_REACH * U = 3 rows


def _profiles(red_rows: dict[tuple[int, int], float], line: tuple[int, int], h: int = 40, w: int = 20
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blurred a* (``red_rows``: (start, stop) -> value), lightness and grey maps of an h x w
    window: skin (0 / grey 300) with the dark line between the lips at rows ``line``
    (lightness 10 below, grey 180)."""
    red = np.zeros((h, w), np.float32)
    for (a, b), v in red_rows.items():
        red[a:b] = v
    light = np.zeros((h, w), np.float32)
    light[line[0]:line[1]] = -10.0
    gray = np.full((h, w), 300.0, np.float32)
    gray[line[0]:line[1]] = 180.0
    red, light, gray = (cv2.GaussianBlur(a, (3, 3), 0) for a in (red, light, gray))
    return red, light, gray


def _closed_pale_mouth() -> tuple[tuple, np.ndarray, np.ndarray]:
    """40 x 20 window of a closed mouth, in skin spreads: a pale upper lip (rows 15-19, a* 2 above
    the skin: its outer edge between rows 14 and 15), the dark line between the lips (rows 20-21,
    lightness 10 below), a red lower lip (rows 22-27, a* 6), skin from row 28; grey brightness 300
    with the line at 180."""
    h, w = 40, 20
    red, light, gray = _profiles({(15, 20): 2.0, (22, 28): 6.0}, (20, 22), h, w)
    z = np.where((np.arange(h) >= 15) & (np.arange(h) < 28), 3.0, -0.5)[:, None] * np.ones((1, w))
    return (red, 1.0, light, 1.0), z.astype(np.float32), gray


def test_top_is_the_pale_upper_lip_edge_above_the_dark_line() -> None:
    """The dark line's upper wall is the strongest rise of a* minus lightness; the edge search
    ends DARK_K rows above the line, so the pale lip's own (weaker) outer edge is found."""
    maps, z, gray = _closed_pale_mouth()
    ytop, ybot = MouthDetector._edges(maps, z, 10.0, 15.0, 27.0, 0, 0, U, None, gray)
    assert ytop == pytest.approx(14.5, abs=0.6)
    assert ybot == pytest.approx(27.5, abs=0.6)
    # without the grey profile the line's wall wins (the behaviour this replaces)
    ytop0, _ = MouthDetector._edges(maps, z, 10.0, 15.0, 27.0, 0, 0, U, None, None)
    assert ytop0 > 18.0


def test_the_dark_line_is_interior_for_the_lip_colour_check() -> None:
    """A closed mouth whose lip blob also took the nose base's shade (rows 3-6, a* 4: its hull
    spans rows 3-27, so the hull's middle is at the dark line, rows 16-17, and far from the skin
    rows 7-11 between the shade and the lip): the upper lip (rows 12-15) ends at 11.5, not at the
    shade's stronger, outer edge (2.5), because skin lies between that edge and the line."""
    h, w = 40, 20
    red, light, gray = _profiles({(3, 7): 4.0, (12, 16): 3.0, (18, 28): 4.0}, (16, 18), h, w)
    rows = np.arange(h)
    lip = ((rows >= 3) & (rows < 7)) | ((rows >= 12) & (rows < 28))
    z = (np.where(lip, 3.0, -0.5)[:, None] * np.ones((1, w))).astype(np.float32)
    ytop, ybot = MouthDetector._edges((red, 1.0, light, 1.0), z, 10.0, 3.0, 27.0, 0, 0, U, None, gray)
    assert ytop == pytest.approx(11.5, abs=0.6)
    assert ybot == pytest.approx(27.5, abs=0.6)


def test_line_start_finds_the_thin_valley_nearest_the_middle() -> None:
    gp = np.full(40, 300.0)
    gp[20:22] = 180.0
    gp[5] = 150.0  # a nostril-like dark row far from the middle
    assert MouthDetector._line_start(gp, 10.0, 30.0, 21.0, 3.0) == 20.0
    # out of reach of the middle: none
    assert MouthDetector._line_start(gp, 10.0, 30.0, 28.0, 3.0) is None
    # a wide dark cavity (much more than 2 DARK_K rows) is no line
    gp2 = np.full(40, 300.0)
    gp2[14:26] = 120.0
    assert MouthDetector._line_start(gp2, 10.0, 30.0, 20.0, 3.0) is None


def test_the_whole_nose_base_is_nose_like_a_split_upper_lip_is_not() -> None:
    """The nose base's shadow (both nostrils and the shade between them, about a fifth of the
    face wide) above the mouth is rejected as a lip piece; an upper lip split off by teeth (as
    wide as the mouth, ~0.35 W) is not, nor is anything at the mouth's height."""
    from server.tracking.mouth import _nose_like
    ley = 30.0
    assert _nose_like(ley - 0.15 * U, 0.22 * U, ley, U)
    assert _nose_like(ley - 0.15 * U, 0.05 * U, ley, U)   # one nostril
    assert not _nose_like(ley - 0.15 * U, 0.35 * U, ley, U)
    assert not _nose_like(ley, 0.22 * U, ley, U)


def _lower_lip_scene(rows: list[tuple[int, int, float, float]], line: tuple[int, int] | None
                     ) -> tuple[tuple, np.ndarray, np.ndarray]:
    """40 x 20 window in skin spreads: ``rows`` = (first, end, a*, lightness) bands; grey 300
    with the dark line (rows ``line``) at 180; z = 2 (lip-coloured) on rows 10-27."""
    h, w = 40, 20
    red = np.zeros((h, w), np.float32)
    light = np.zeros((h, w), np.float32)
    for r0, r1, a, l_ in rows:
        red[r0:r1], light[r0:r1] = a, l_
    gray = np.full((h, w), 300.0, np.float32)
    if line is not None:
        gray[line[0]:line[1]] = 180.0
    red, light, gray = (cv2.GaussianBlur(a, (3, 3), 0) for a in (red, light, gray))
    z = np.where((np.arange(h) >= 10) & (np.arange(h) < 28), 2.0, -0.5)[:, None] * np.ones((1, w))
    return (red, 1.0, light, 1.0), z.astype(np.float32), gray


def test_a_dark_pursed_lower_lip_ends_where_the_lightness_reaches_the_skin() -> None:
    """A dark lower lip (rows 15-21, 4 spreads darker than the skin) over a flushed chin (rows
    22-27, a* still above the skin's): the lip's edge is the lightness rise at row 21.5, not the
    flush's a* fall at 27.5."""
    bands = [(10, 13, 4.0, -3.0), (13, 15, 4.0, -12.0), (15, 22, 4.0, -4.0), (22, 28, 2.0, 0.0)]
    maps, z, gray = _lower_lip_scene(bands, (13, 15))
    _, ybot = MouthDetector._edges(maps, z, 10.0, 10.0, 27.0, 0, 0, U, None, gray, 0.0)
    assert ybot == pytest.approx(21.5, abs=0.6)
    _, ybot0 = MouthDetector._edges(maps, z, 10.0, 10.0, 27.0, 0, 0, U, None, gray, None)
    assert ybot0 == pytest.approx(27.5, abs=0.6)


def test_a_dark_band_over_a_redder_lower_lip_is_not_the_lip() -> None:
    """A dark band (a tongue / the mouth's shade, rows 15-20) above a redder, lighter lower lip
    (rows 21-27; the rise in lightness outdoes the one in a*, so a* minus lightness falls at the
    band's end): the edge stays the lower lip's (27.5), not the dark band's end."""
    bands = [(10, 13, 4.0, -3.0), (13, 15, 4.0, -12.0), (15, 21, 2.0, -4.0), (21, 28, 3.5, 0.0)]
    maps, z, gray = _lower_lip_scene(bands, (13, 15))
    # (the lip blob's hull ends at row 22: the dark line is within reach of its middle)
    _, ybot = MouthDetector._edges(maps, z, 10.0, 10.0, 22.0, 0, 0, U, None, gray, 0.0)
    assert ybot == pytest.approx(27.5, abs=0.6)


def test_a_lit_lower_lip_keeps_the_colour_edge() -> None:
    """A lower lip as light as the skin (lit from above) is no dark lip: the a* edge stands."""
    bands = [(10, 13, 4.0, -3.0), (13, 15, 4.0, -12.0), (15, 22, 4.0, 0.0), (22, 25, 0.0, -3.0)]
    maps, z, gray = _lower_lip_scene(bands, (13, 15))
    _, ybot = MouthDetector._edges(maps, z, 10.0, 10.0, 22.0, 0, 0, U, None, gray, 0.0)
    assert ybot == pytest.approx(21.5, abs=0.6)


def _teeth_window(upper: bool, lower: bool, teeth: bool) -> tuple[np.ndarray, np.ndarray]:
    """A 30 x 40 BGR window of skin with pale lip bands (labels 1 above, 2 below, 12 columns
    wide) around a teeth band (rows 12-14: bright, grey); the label image of the lip bands."""
    win = np.empty((30, 40, 3), np.uint8)
    win[:] = (120, 140, 190)               # skin
    win[20:, :] = (130, 150, 200)          # lit chin: brighter, but skin-coloured
    labels = np.zeros((30, 40), np.int32)
    if upper:
        win[8:12, 14:26] = (115, 120, 185)
        labels[8:12, 14:26] = 1
    if teeth:
        win[12:15, 14:26] = (235, 235, 235)
    if lower:
        win[15:20, 14:26] = (115, 120, 185)
        labels[15:20, 14:26] = 2
    return win, labels


def test_teeth_between_two_lip_blobs_seed_them() -> None:
    win, labels = _teeth_window(True, True, True)
    seeds = MouthDetector._teeth_seeds(win, labels, 3, U)
    assert seeds.tolist() == [False, True, True]


@pytest.mark.parametrize("upper,lower,teeth", [(False, True, True), (True, False, True), (True, True, False)])
def test_teeth_seeds_need_teeth_with_lips_on_both_sides(upper: bool, lower: bool, teeth: bool) -> None:
    win, labels = _teeth_window(upper, lower, teeth)
    seeds = MouthDetector._teeth_seeds(win, labels, 3, U)
    assert not seeds.any()


def test_teeth_rows_below_the_lips_need_a_lower_lip_below_them() -> None:
    """Rows below the lip blob flagged as teeth (lit chin skin under a dark pursed lip is
    brighter than the lips and paler than the skin) with skin below them are not teeth: the
    dark lip's edge (21.5) stands.  With lip colour below them they are (lower teeth with the
    lower lip under them): the bottom is searched below them."""
    bands = [(10, 13, 4.0, -3.0), (13, 15, 4.0, -12.0), (15, 22, 4.0, -4.0), (22, 28, 2.0, 0.0)]
    maps, z, gray = _lower_lip_scene(bands, (13, 15))
    teeth = np.zeros(40, bool)
    teeth[28:31] = True
    _, ybot = MouthDetector._edges(maps, z, 10.0, 10.0, 27.0, 0, 0, U, teeth, gray, 0.0)
    assert ybot == pytest.approx(21.5, abs=0.6)
    # a lower lip under the flagged rows: red, lip-coloured rows 31-34
    red = maps[0].copy()
    red[31:35] = 5.0
    red = cv2.GaussianBlur(red, (3, 3), 0)
    z2 = z.copy()
    z2[31:35] = 3.0
    _, ybot2 = MouthDetector._edges((red, 1.0, maps[2], 1.0), z2, 10.0, 10.0, 27.0, 0, 0, U, teeth, gray, 0.0)
    assert ybot2 > 30.0


def _flushed_chin_mouth() -> tuple[tuple, np.ndarray, np.ndarray]:
    """34 x 20 window of a closed mouth whose lip blob took a flushed chin: upper lip rows 15-19
    (a* 2), the dark line rows 20-21, lower lip rows 22-27 (a* 6), skin at row 28, the chin's
    flush rows 29-31 (a* 2, z 1.5: joined to the blob), then skin darker than the window's
    (z -1.5, below the lip threshold's mirrored bound) on rows 32-33, the window's last rows."""
    h, w = 34, 20
    red, light, gray = _profiles({(15, 20): 2.0, (22, 28): 6.0, (29, 32): 2.0}, (20, 22), h, w)
    zr = np.full(h, -0.5, np.float32)
    zr[15:28], zr[29:32], zr[32:34] = 3.0, 1.5, -1.5
    return (red, 1.0, light, 1.0), zr[:, None] * np.ones((1, w), np.float32), gray


def test_rows_below_a_flushed_chin_are_not_the_mouth_interior() -> None:
    """The rows under the flush are clearly below the skin's colour, like teeth or a dark gap,
    but no lip lies below them: they are not the mouth's interior, so the lower lip's edge
    (27.5) is found, not the bottom of the chin (32-33)."""
    maps, z, gray = _flushed_chin_mouth()
    ytop, ybot = MouthDetector._edges(maps, z, 10.0, 15.0, 32.0, 0, 0, U, None, gray)
    assert ybot == pytest.approx(27.5, abs=0.6)
    assert ytop == pytest.approx(14.5, abs=0.6)


def test_rows_below_the_skins_colour_between_the_lips_stay_interior() -> None:
    """The same rows with a lower lip under them (a dark gap of an open mouth) are interior:
    the bottom is searched below them, on the lower lip's edge."""
    h, w = 40, 20
    red, light, gray = _profiles({(10, 15): 4.0, (22, 28): 6.0}, (15, 16), h, w)
    zr = np.full(h, -0.5, np.float32)
    zr[10:15], zr[17:21], zr[21:28] = 3.0, -3.0, 3.0
    z = zr[:, None] * np.ones((1, w), np.float32)
    _, ybot = MouthDetector._edges((red, 1.0, light, 1.0), z, 10.0, 10.0, 27.0, 0, 0, U, None, gray)
    assert ybot == pytest.approx(27.5, abs=0.6)


@pytest.mark.parametrize("rows, zp, kept", [
    ([5, 6, 30, 31], [0.0] * 5 + [-2.0, -2.0] + [3.0] * 3 + [0.0] * 30, [5, 6]),   # lip at 7-9
    ([5, 6], [0.0] * 40, []),                                                        # no lip at all
    ([30, 31], [0.0] * 33 + [3.0] + [0.0] * 6, [30, 31]),                             # lip 2 rows under
    ([30, 31], [0.0] * 38 + [3.0] * 2, []),                                           # lip out of reach
])
def test_with_lip_below_trims_only_the_unsupported_lowest_rows(rows: list[int], zp: list[float],
                                                               kept: list[int]) -> None:
    out = MouthDetector._with_lip_below(np.asarray(rows), np.asarray(zp), 5)
    assert out.tolist() == kept
