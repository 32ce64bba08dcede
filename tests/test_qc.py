"""``transfer --qc``: the QC pictures show each point where it is (marker pixel, slice content),
and the page loads every image in a real headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from data_modules.io import load_volume
from gnnreg.qc import MARKER_RGB, PANEL_PIXELS, panel_centre, write_qc
from gnnreg.registration.inference import Segmentation
from gnnreg.registration.points_io import PointSet
from tests.conftest import box_case

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name) or (f"/usr/bin/{name}" if Path(f"/usr/bin/{name}").is_file() else None)
        if found:
            return found
    pytest.skip("no chromium binary (Debian: apt-get install -y chromium; `make test` installs it)")


def box_seg(lo: np.ndarray, hi: np.ndarray) -> Segmentation:
    """A 'deformed mesh' that is the box's own surface (world mm)."""
    mesh = trimesh.creation.box(bounds=np.stack([lo, hi]))
    return Segmentation(np.asarray(mesh.vertices), np.asarray(mesh.faces), None, (lo + hi) / 2, np.eye(4),
                        np.zeros((1, 1, 1)))


@pytest.fixture(scope="module")
def qc(tmp_path_factory):
    """A QC folder of two points in a bright box (label 22 voxels 12..28 x 10..30 x 8..22 at 2 mm)."""
    tmp = tmp_path_factory.mktemp("qc")
    box_case(tmp)
    volume = load_volume(tmp / "images" / "box.nii.gz")
    lo, hi = np.array([23.0, 19.0, 15.0]), np.array([55.0, 59.0, 43.0])  # the box's voxel boxes' world extent
    seg = box_seg(lo, hi)
    points = PointSet(["centre", "edge point"], np.array([(lo + hi) / 2, [30.0, 39.0, 29.0]]))
    moved = points.points + np.array([1.0, 0.0, 0.0])
    flags = {"outside_hull": np.array([False, True]), "outside_image": np.array([False, False])}
    page = write_qc(tmp / "qc", points, moved, flags, volume, seg, volume, seg, vertebra="L3", title="box -> box")
    return {"page": page, "points": points, "moved": moved, "lo": lo, "hi": hi}


def test_qc_files_show_each_point_at_its_pixel(qc):
    import matplotlib.image as mpimg

    folder = qc["page"].parent
    pngs = sorted(folder.glob("*.png"))
    assert [p.name for p in pngs] == ["000_centre.png", "001_edge_point.png"]
    img = (mpimg.imread(pngs[1])[..., :3] * 255).round().astype(int)
    assert img.shape == (2 * PANEL_PIXELS, 3 * PANEL_PIXELS, 3)
    for row in (0, 1):
        for column in (0, 1, 2):
            r, c = panel_centre(row, column)
            assert tuple(img[r, c]) == MARKER_RGB, (row, column)
    # the slice is centred on the point: in the source's axial panel (x right, y up; 0.5 mm per pixel) the
    # point (30, 39, 29) lies 7 mm inside the box's x = 23 mm face: bright 4 mm to its right, dark 12 mm left
    r, c = panel_centre(0, 0)
    per_mm = PANEL_PIXELS / 96.0
    inside, outside = img[r, c + int(4 * per_mm)], img[r, c - int(12 * per_mm)]
    assert inside.mean() > 130 and outside.mean() < 80, (inside, outside)
    # sagittal (y right, z up): the box's top face z = 43 mm is 14 mm above the point
    r, c = panel_centre(0, 2)
    assert img[r - int(10 * per_mm), c].mean() > 130 and img[r - int(18 * per_mm), c].mean() < 80


def test_qc_page_lists_points_and_flags(qc):
    text = qc["page"].read_text()
    assert "http://" not in text and "https://" not in text  # no network
    assert text.count("<img ") == 2 and text.count("data:image/png;base64,") == 2
    assert "edge point" in text and "outside_hull" in text and "30.0, 39.0, 29.0" in text and "31.0, 39.0, 29.0" in text


def test_qc_page_loads_every_image_in_headless_chromium(qc):
    with tempfile.TemporaryDirectory() as profile:
        res = subprocess.run([chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--virtual-time-budget=5000",
                              "--dump-dom", qc["page"].as_uri()], capture_output=True, text=True, timeout=120)
    found = re.search(r'<pre id="qc-check">loaded:\[([0-9,]*)\]</pre>', res.stdout)
    assert found, res.stdout[-2000:] + res.stderr[-2000:]
    widths = [int(w) for w in found.group(1).split(",")]
    assert widths == [3 * PANEL_PIXELS] * 2
