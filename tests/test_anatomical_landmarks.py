"""Anatomical landmarks from a mask (data_modules.anatomical_landmarks) against the phantom
generator's exact ones (data_modules.phantom_landmarks), and on a scan that cuts the vertebra."""

from __future__ import annotations

import numpy as np
import pytest

from data_modules.anatomical_landmarks import (
    LANDMARKS,
    border_sides,
    vertebra_frame,
    vertebra_landmarks,
)
from data_modules.phantom_landmarks import central_landmarks
from data_modules.phantoms import make_phantom
from gnnreg import SUBREGIONS

SPACING = 2.0
#: the generator's name of each landmark
EXACT = {"body centre": "VB centre", "spinous tip": "SP tip", "right TP tip": "RTP tip", "left TP tip": "LTP tip"}
#: tolerance (mm): a voxel for the body's centroid (the warp bends the body, so its centroid is off
#: the warped centre), two voxels for a tip (an extreme of a voxelised mask)
TOLERANCE = {"body centre": SPACING, "spinous tip": 2 * SPACING, "right TP tip": 2 * SPACING,
             "left TP tip": 2 * SPACING}


@pytest.fixture(scope="module")
def case():
    # PIR storage: voxel axes run posterior, inferior, right, so world sides differ from array sides
    return make_phantom(0, SPACING, orientation="PIR")


def body_mask(case):
    return case.subregions == SUBREGIONS.index("VB") + 1


def test_landmarks_match_the_generators(case):
    mask = case.labels == case.central_label
    found = vertebra_landmarks(mask, case.affine, body_mask=body_mask(case))
    exact = central_landmarks(case.params)
    assert list(found.points) == list(LANDMARKS) and not found.missing and found.cut_sides == ()
    for name, point in found.points.items():
        error = np.linalg.norm(point - exact[EXACT[name]])
        assert error < TOLERANCE[name], (name, error)
    # this phantom's spinous process slopes down: its most posterior voxel is the upper corner of
    # its end face, well above the tip the direction through the process finds
    posterior = vertebra_landmarks(mask, case.affine, body_mask=body_mask(case), spinous_mm=0.1)
    assert np.linalg.norm(posterior.points["spinous tip"] - exact["SP tip"]) > TOLERANCE["spinous tip"]
    # the frame: right-handed, anterior towards the body, right towards world +x
    frame = found.frame
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame) > 0 and frame[0, 0] > 0.9
    # the same points from the body centre given as a point (a VerSe centroid file's way)
    given = vertebra_landmarks(mask, case.affine, body_centre=found.points["body centre"])
    for name in LANDMARKS:
        np.testing.assert_allclose(given.points[name], found.points[name])


def test_a_scan_that_cuts_the_left_side(case):
    mask = case.labels == case.central_label
    whole = vertebra_landmarks(mask, case.affine, body_mask=body_mask(case))
    right_axis = 2  # PIR: the array's last axis runs to the patient's right
    first = int(np.argwhere(mask.any(axis=(0, 1)))[0, 0])
    keep = slice(first + 4, None)  # the image now starts four voxels inside the left transverse process
    cut_mask, cut_body = mask[:, :, keep], body_mask(case)[:, :, keep]
    shift = np.eye(4)
    shift[right_axis, 3] = keep.start
    affine = case.affine @ shift
    assert border_sides(cut_mask, affine) == ("L",)
    cut = vertebra_landmarks(cut_mask, affine, body_mask=cut_body)
    assert cut.cut_sides == ("L",)
    assert list(cut.missing) == ["left TP tip"] and "left" in cut.missing["left TP tip"]
    np.testing.assert_allclose(cut.points["body centre"], whole.points["body centre"], atol=1e-9)
    for name in ("spinous tip", "right TP tip"):  # the frame moves a little with the mask's centroid
        assert np.linalg.norm(cut.points[name] - whole.points[name]) < SPACING, name
    # cut through the body as well: its centroid no longer counts, the tips left in the image still do
    middle = int(np.rint(np.argwhere(cut_body).mean(axis=0)[right_axis]))
    half = vertebra_landmarks(cut_mask[:, :, :middle], affine, body_mask=cut_body[:, :, :middle])
    assert set(half.missing) == {"body centre", "right TP tip", "left TP tip"}
    assert half.cut_sides == ("R", "L")


def test_border_sides_and_frame_follow_the_affine():
    mask = np.zeros((5, 6, 7), bool)
    mask[0, 2:4, 3] = True  # first slice of axis 0
    flip = np.diag([-1.0, 1.0, 1.0, 1.0])  # axis 0 runs to the left
    assert border_sides(mask, np.eye(4)) == ("L",) and border_sides(mask, flip) == ("R",)
    pir = np.array([[0, 0, 1.0, 0], [-1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1]])
    assert border_sides(mask, pir) == ("A",)  # axis 0 runs posterior: its first slice is anterior
    frame = vertebra_frame(np.array([0.0, 10.0, 1.0]), np.zeros(3))
    np.testing.assert_allclose(frame[0], [1, 0, 0])
    np.testing.assert_allclose(frame[1], np.array([0, 10.0, 1.0]) / np.hypot(10, 1))
    with pytest.raises(ValueError, match="coincides"):
        vertebra_frame(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="empty mask"):
        vertebra_landmarks(np.zeros((3, 3, 3)), np.eye(4), body_centre=np.zeros(3))
