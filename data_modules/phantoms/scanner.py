"""The simulated scanner: where real CT scanners differ (calibration, reconstruction kernel, slice
thickness, acquisition grid, correlated noise, reconstruction field of view), sampled per case and
applied to the ideal HU volume."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from data_modules.phantoms.anatomy import MARGIN_MM
from data_modules.phantoms.rendering import RENDER_BLUR_MM


def _sample_scanner(rng: np.random.Generator) -> dict:
    """Where scanners differ: calibration (scale, offset), reconstruction kernel (in-plane blur),
    slice thickness, acquisition grid (resampled to the output spacing), noise level and texture,
    reconstruction field of view and its padding value."""
    in_plane, slice_spacing = rng.uniform(0.5, 1.5), rng.uniform(0.5, 3.0)
    return {"scale": rng.uniform(0.9, 1.1), "offset": rng.uniform(-30, 30),
            "kernel_mm": rng.uniform(0.3, 0.9), "acquisition_mm": [in_plane, in_plane, slice_spacing],
            "slice_thickness_mm": slice_spacing * rng.uniform(1.0, 1.5),
            "noise": rng.uniform(10, 90), "noise_grain": rng.uniform(0.2, 0.8),
            "fov_circle": bool(rng.random() < 0.5), "fov_radius_u": rng.uniform(0, 1),
            "padding": float(rng.choice([-1024.0, -2048.0]))}


def _scan(image: np.ndarray, cancellous: np.ndarray, labels: np.ndarray, scene: dict, spacing: float,
          rng: np.random.Generator) -> np.ndarray:
    """The scanner applied to the ideal HU volume (voxel axes = scanner axes, axis 2 = slices):
    trabecular texture in the cancellous bone, calibration, anisotropic blur (kernel and slice
    thickness), sampling on the acquisition grid with correlated noise, resampling (linear) to the
    output grid, the reconstruction field of view; int16 HU."""
    hu, sc = scene["hu"], scene["scanner"]
    # trabecular texture: band-pass noise of grain ``texture_mm``, fading where voxels average it out
    grain = hu["texture_mm"] / spacing
    texture = ndimage.gaussian_filter(rng.standard_normal(image.shape, dtype=np.float32), max(grain, 0.35))
    texture = np.tanh(1.5 * texture / max(float(texture.std()), 1e-6))
    image += texture * cancellous * np.float32(hu["texture"] * min(1.0, grain) ** 1.5)
    image = image * np.float32(sc["scale"]) + np.float32(sc["offset"])
    acquisition = np.asarray(sc["acquisition_mm"], float)
    # blur beyond the render's own: kernel in plane, slice profile (FWHM = thickness) along axis 2
    # (a kernel no sharper than the acquisition grid, as reconstruction filters are)
    in_plane = max(sc["kernel_mm"], 0.42 * acquisition[0])
    kernel = np.array([in_plane, in_plane, math.hypot(in_plane, sc["slice_thickness_mm"] / 2.355)])
    extra = np.sqrt(np.maximum(kernel**2 - RENDER_BLUR_MM**2, 0.0))
    image = ndimage.gaussian_filter(image, extra / spacing, truncate=3.0)
    # sample on the acquisition grid (where coarser than the output), add noise there, resample back
    coarse = np.maximum(np.round(np.asarray(image.shape) * spacing / np.maximum(acquisition, spacing)), 2).astype(int)
    resampled = not np.array_equal(coarse, image.shape)
    if resampled:
        image = ndimage.zoom(image, coarse / np.asarray(image.shape), order=1, grid_mode=False)
    noise = ndimage.gaussian_filter(rng.standard_normal(image.shape, dtype=np.float32), sc["noise_grain"])
    image += noise * np.float32(sc["noise"] / max(float(noise.std()), 1e-6))
    if resampled:
        image = ndimage.zoom(image, np.asarray(labels.shape) / np.asarray(image.shape), order=1, grid_mode=False)
        image = image[tuple(slice(0, s) for s in labels.shape)]
    image = np.clip(np.rint(image), -1024, 3071).astype(np.int16)
    if sc["fov_circle"]:  # circular reconstruction FOV (in the slice plane) clear of the central vertebra
        ij = np.argwhere((labels == scene["labels"]["central"]).any(axis=2))
        centre = (np.asarray(image.shape[:2]) - 1) / 2.0
        near = np.sqrt(((ij - centre) ** 2).sum(1)).max() + MARGIN_MM / spacing
        far = np.linalg.norm(centre)
        if near < far:
            radius = near + sc["fov_radius_u"] * (far - near)
            gi, gj = np.ogrid[: image.shape[0], : image.shape[1]]
            outside = (gi - centre[0]) ** 2 + (gj - centre[1]) ** 2 > radius**2
            image[outside] = np.int16(sc["padding"])
    return image
