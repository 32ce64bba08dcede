"""Dense displacement fields of the learning-based baselines, and how they carry images and points.

Convention (VoxelMorph's and DeepReg's): a network sees a moving and a fixed crop of one shape
and predicts a displacement ``u`` on the FIXED grid, in voxels along the crop axes (i, j, k), with

    warped(x) = moving(x + u(x))            x a fixed-crop voxel position

so a fixed voxel ``x`` corresponds to the moving voxel ``x + u(x)``. With an affine pre-alignment
(:mod:`gnnreg.baselines.prealign`) the network sees the moving crop already resampled through a
voxel map ``V`` (fixed-crop voxel -> moving-crop voxel, 4x4) and the composed map is

    fixed voxel x  ->  moving voxel V (x + u(x))

(``warp(..., affine=V)``, ``DenseField(..., affine=V)``; ``V`` = identity without one). Hence

* images and masks go moving -> fixed by resampling (:func:`warp`, ``grid_sample``);
* points go fixed -> moving by sampling ``u`` (:meth:`DenseField.fixed_to_moving`, exact up to
  trilinear interpolation);
* points go moving -> fixed by inverting the map, solving ``x + u(x) = q`` with the fixed-point
  iteration ``x <- q - u(x)`` (:meth:`DenseField.moving_to_fixed`; it converges where ``u`` is a
  contraction, ``|grad u| < 1``, which any fold-free field of these networks is in practice).

The two crops generally sit at different world positions; each carries its own crop voxel ->
world affine (:func:`crop_to_world`), so every point a :class:`DenseField` returns is in world mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from gnnreg.mesh import frames
from gnnreg.registration.interpolator import TransferResult

__all__ = ["DenseField", "crop_to_world", "identity_grid", "item_crop_to_world", "sample_field", "voxel_to_normalised",
           "warp"]


def crop_to_world(item: dict) -> np.ndarray:
    """Crop voxel (i, j, k) -> world mm affine of a :func:`data_modules.dataset.crop_item` dict:
    ``model_to_world @ frames.model_frame(shape, spacing)``.

    The model frame scales voxels by ``spacing / half_extent_mm = 2 / (max(shape) - 1)``, which
    does not depend on the spacing, so none is needed here (``tests/test_baselines.py`` checks
    this against :func:`gnnreg.mesh.frames.model_frame` at two spacings)."""
    if "model_to_world" not in item or "image" not in item:
        raise ValueError("crop_to_world: item needs 'model_to_world' and 'image' (a crop_item dict)")
    shape = tuple(int(s) for s in item["image"].shape[-3:])
    m2w = np.asarray(torch.as_tensor(item["model_to_world"]).double().cpu().numpy())
    return m2w @ frames.model_frame(shape, 1.0)


def item_crop_to_world(item: dict) -> np.ndarray:
    """A crop dict's voxel -> world affine: its own ``crop_to_world`` entry when it has one (the
    baselines' reference item), else :func:`crop_to_world`."""
    return np.asarray(item["crop_to_world"], np.float64) if "crop_to_world" in item else crop_to_world(item)


def voxel_to_normalised(shape: tuple[int, int, int]) -> np.ndarray:
    """4x4 affine: crop voxel (i, j, k) -> ``grid_sample`` coordinates in voxel-axis order
    (``align_corners=True``), composed from :mod:`gnnreg.mesh.frames`."""
    return frames.model_to_normalised(shape, 1.0) @ frames.model_frame(shape, 1.0)


def identity_grid(shape: tuple[int, int, int], device=None, dtype=torch.float32) -> torch.Tensor:
    """Voxel positions (3, X, Y, Z): ``grid[:, i, j, k] = (i, j, k)``."""
    axes = [torch.arange(n, device=device, dtype=dtype) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=0)


def _to_grid(points_vox: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """Voxel positions (..., 3) in (i, j, k) -> ``grid_sample`` grid (..., 3) in (x, y, z)."""
    affine = torch.as_tensor(voxel_to_normalised(shape), dtype=points_vox.dtype, device=points_vox.device)
    return frames.to_grid(points_vox, affine)


def warp(volume: torch.Tensor, displacement: torch.Tensor, mode: str = "bilinear",
         padding_mode: str = "border", affine: torch.Tensor | None = None) -> torch.Tensor:
    """``warped(x) = volume(V (x + u(x)))``: resample moving ``volume`` (B, C, X, Y, Z) onto the
    fixed grid through ``displacement`` (B, 3, X, Y, Z), voxels along (i, j, k), composed with the
    pre-alignment's voxel map ``affine`` (B, 4, 4) fixed voxel -> moving voxel when given."""
    if volume.ndim != 5 or displacement.ndim != 5 or displacement.shape[1] != 3:
        raise ValueError(f"warp: expected volume (B, C, X, Y, Z) and displacement (B, 3, X, Y, Z), got "
                         f"{tuple(volume.shape)} and {tuple(displacement.shape)}")
    if volume.shape[2:] != displacement.shape[2:] or volume.shape[0] != displacement.shape[0]:
        raise ValueError(f"warp: volume {tuple(volume.shape)} and displacement {tuple(displacement.shape)} "
                         "must share batch size and grid")
    shape = tuple(displacement.shape[2:])
    positions = (identity_grid(shape, displacement.device, displacement.dtype) + displacement).permute(0, 2, 3, 4, 1)
    if affine is not None:
        a = torch.as_tensor(affine, dtype=positions.dtype, device=positions.device)
        if a.shape != (volume.shape[0], 4, 4):
            raise ValueError(f"warp: affine must be (B, 4, 4) with B = {volume.shape[0]}, got {tuple(a.shape)}")
        positions = torch.einsum("bij,bxyzj->bxyzi", a[:, :3, :3], positions) + a[:, None, None, None, :3, 3]
    grid = _to_grid(positions, shape)
    return F.grid_sample(volume.to(displacement.dtype), grid, mode=mode, padding_mode=padding_mode,
                         align_corners=frames.ALIGN_CORNERS)


def sample_field(displacement: torch.Tensor, points_vox: torch.Tensor) -> torch.Tensor:
    """Trilinear ``u`` (3, X, Y, Z) at voxel positions (N, 3); beyond the grid the border value."""
    shape = tuple(displacement.shape[1:])
    grid = _to_grid(points_vox.to(displacement.dtype), shape).reshape(1, -1, 1, 1, 3)
    out = F.grid_sample(displacement[None], grid, mode="bilinear", padding_mode="border",
                        align_corners=frames.ALIGN_CORNERS)
    return out.reshape(3, -1).T


@dataclass
class DenseField:
    """A displacement ``u`` (3, X, Y, Z) on the fixed crop grid (voxels, ``float64`` on the CPU),
    with both crops' voxel -> world affines and the pre-alignment's voxel map ``affine`` (fixed
    voxel -> moving voxel, applied after ``u``; None = identity).

    Point transfers return :class:`TransferResult`; ``outside_hull`` flags points that left the
    fixed grid (where ``u`` is extended by its border value) or whose inversion did not converge.
    """

    displacement: torch.Tensor
    fixed_to_world: np.ndarray
    moving_to_world: np.ndarray
    affine: np.ndarray | None = None

    def __post_init__(self):
        u = torch.as_tensor(self.displacement).detach()
        if u.ndim == 5 and u.shape[0] == 1:
            u = u[0]
        if u.ndim != 4 or u.shape[0] != 3:
            raise ValueError(f"DenseField: displacement must be (3, X, Y, Z), got {tuple(u.shape)}")
        self.displacement = u.double().cpu()
        self.fixed_to_world = np.asarray(self.fixed_to_world, dtype=np.float64)
        self.moving_to_world = np.asarray(self.moving_to_world, dtype=np.float64)
        self.affine = np.eye(4) if self.affine is None else np.asarray(self.affine, dtype=np.float64)
        if self.affine.shape != (4, 4):
            raise ValueError(f"DenseField: affine must be 4x4, got {self.affine.shape}")

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.displacement.shape[1:])

    def _inside(self, vox: np.ndarray, tol: float = 1e-6) -> np.ndarray:
        upper = np.asarray(self.shape, dtype=np.float64) - 1.0
        return ((vox >= -tol) & (vox <= upper + tol)).all(axis=1)

    def _u(self, vox: np.ndarray) -> np.ndarray:
        return sample_field(self.displacement, torch.from_numpy(vox)).numpy()

    def fixed_to_moving(self, points_world) -> TransferResult:
        """World points of the fixed image -> the moving image: ``M_m V (x + u(x))``, x = M_f^-1 p."""
        p = _points(points_world)
        x = frames.world_to_voxel(self.fixed_to_world, p)
        moved = frames.voxel_to_world(self.moving_to_world @ self.affine, x + self._u(x))
        return TransferResult(moved, ~self._inside(x))

    def moving_to_fixed(self, points_world, max_iter: int = 200, tol_vox: float = 1e-4) -> TransferResult:
        """World points of the moving image -> the fixed image: solve ``x + u(x) = q`` for the
        fixed voxel x (q = ``V^-1`` of the point's moving voxel) by the fixed-point iteration
        ``x <- q - u(x)`` from ``x = q``; returns ``M_f x``."""
        p = _points(points_world)
        q = frames.world_to_voxel(self.moving_to_world @ self.affine, p)
        x = q.copy()
        for _ in range(max_iter):
            x_new = q - self._u(x)
            step = np.abs(x_new - x).max(axis=1) if len(x) else np.zeros(0)
            x = x_new
            if (step <= tol_vox).all():
                break
        residual = np.abs(x + self._u(x) - q).max(axis=1)
        outside = ~self._inside(x) | ~(residual <= 10 * tol_vox)
        return TransferResult(frames.voxel_to_world(self.fixed_to_world, x), outside)

    def warp(self, volume, mode: str = "bilinear") -> torch.Tensor:
        """Moving-grid volume (C, X, Y, Z) -> fixed grid (C, X, Y, Z) (float64)."""
        v = torch.as_tensor(volume)
        if v.ndim != 4 or tuple(v.shape[1:]) != self.shape:
            raise ValueError(f"DenseField.warp: volume must be (C, {', '.join(map(str, self.shape))}), "
                             f"got {tuple(v.shape)}")
        return warp(v[None].double(), self.displacement[None], mode=mode,
                    affine=torch.from_numpy(self.affine)[None])[0]


def _points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape == (3,):
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p
