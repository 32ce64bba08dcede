"""The reference mesh (the paper's template M^ref): one training vertebra's surface, strongly
smoothed "to remove the unsmooth and personalized details" and decimated to a configured vertex
count, with its sub-region labels (nearest ground-truth vertex) and target points.

The target points are the source vertebra's own (its prepared sample's: sub-region centroids of
its ground-truth surface), defined exactly as every target vertebra's, not centroids of the
smoothed, decimated mesh's labelled vertices: those lie off them (the smoothing moves the
surface), an offset every method's TRE-reference would carry."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from data_modules.preprocess import VertebraSample, available_targets
from gnnreg.atomic import atomic_write
from gnnreg.mesh import frames
from gnnreg.mesh.decimate import decimate
from gnnreg.mesh.io import read_ply, write_ply
from gnnreg.mesh.surface import check_closed_manifold, mask_to_mesh, smooth_reference


@dataclass
class ReferenceMesh:
    verts: np.ndarray                 # (V, 3) world mm of the source vertebra's image
    faces: np.ndarray                 # (F, 3)
    subregion: np.ndarray | None      # (V,) ids 1..10
    crop_to_world: np.ndarray         # centred crop of the source vertebra (no random offset)
    case: str = ""
    vertebra: str = ""
    targets: dict[str, np.ndarray] = field(default_factory=dict)

    def model_verts(self, crop_shape, spacing: float) -> np.ndarray:
        """Vertices in the model frame of a crop of ``crop_shape`` (the network's input mesh)."""
        to_model = frames.model_frame(crop_shape, spacing) @ np.linalg.inv(self.crop_to_world)
        return frames.apply_affine(to_model, self.verts).astype(np.float32)

    def save(self, path: str | Path) -> None:
        """PLY (world mm, per-vertex ``label``) plus a ``.npz`` sidecar with the source crop's
        affine and provenance; both written atomically."""
        path = Path(path)
        write_ply(path, self.verts, self.faces, labels=self.subregion)
        names = list(self.targets)
        points = np.asarray([self.targets[n] for n in names], np.float64).reshape(-1, 3)
        with atomic_write(path.with_suffix(".npz")) as tmp:
            np.savez(tmp, crop_to_world=self.crop_to_world, case=self.case, vertebra=self.vertebra,
                     target_names=np.asarray(names, dtype=str), target_points=points)

    @classmethod
    def load(cls, path: str | Path, name: str | None = None) -> ReferenceMesh:
        path = Path(path)
        ply = read_ply(path)
        mesh = trimesh.Trimesh(ply["verts"], ply["faces"], process=False)
        check_closed_manifold(mesh, name or str(path))
        meta = np.load(path.with_suffix(".npz"))
        labels = ply.get("labels")
        if "target_names" in meta.files:
            targets = {str(n): meta["target_points"][i] for i, n in enumerate(meta["target_names"])}
        else:  # a cache written before the targets were stored: the mesh's own centroids
            targets = available_targets(ply["verts"], labels) if labels is not None else {}
        return cls(np.asarray(ply["verts"], np.float32), np.asarray(ply["faces"], np.int64), labels,
                   meta["crop_to_world"], str(meta["case"]), str(meta["vertebra"]), targets)


def centred_crop_to_world(sample: VertebraSample) -> np.ndarray:
    shift = np.eye(4)
    shift[:3, 3] = sample.margin
    return sample.crop_to_world @ shift


def reference_from_mask(mask: np.ndarray, crop_to_world: np.ndarray, gt_verts: np.ndarray,
                        gt_labels: np.ndarray | None, n_vertices: int, smoothing_iterations: int,
                        name: str) -> tuple[trimesh.Trimesh, np.ndarray | None]:
    """A reference-style surface of a vertebra mask: marching cubes, strong smoothing, decimation
    to ``n_vertices`` (0: none); sub-region labels from the nearest ground-truth vertex."""
    mesh = mask_to_mesh(mask, crop_to_world, smoothing_iterations=0, name=name)
    mesh = smooth_reference(mesh, smoothing_iterations)
    if 0 < n_vertices < len(mesh.vertices):  # 0 = keep the marching-cubes resolution
        mesh = decimate(mesh, n_vertices)
    check_closed_manifold(mesh, name)
    labels = None
    if gt_labels is not None:
        labels = np.asarray(gt_labels)[cKDTree(gt_verts).query(np.asarray(mesh.vertices))[1]]
    return mesh, labels


def build_reference(sample: VertebraSample, n_vertices: int, smoothing_iterations: int) -> ReferenceMesh:
    mesh, labels = reference_from_mask(sample.mask, sample.crop_to_world, sample.verts, sample.subregion,
                                       n_vertices, smoothing_iterations,
                                       name=f"reference {sample.case} {sample.vertebra}")
    verts = np.asarray(mesh.vertices, dtype=np.float32)
    if sample.targets:  # the vertebra's own target points (module docstring)
        targets = {n: np.asarray(p, np.float64) for n, p in sample.targets.items()}
    else:
        targets = available_targets(verts, labels) if labels is not None else {}
    return ReferenceMesh(verts, np.asarray(mesh.faces, np.int64), labels, centred_crop_to_world(sample),
                         sample.case, sample.vertebra, targets)


#: at most this many training vertebrae enter the medoid search (drawn with the data seed beyond it)
MEDOID_MAX_VERTEBRAE = 40


def medoid(surfaces, normals, *, trim: float = 0.1) -> tuple[int, np.ndarray]:
    """The medoid shape among vertebra surfaces: the index of the one that the others differ least
    from once pose is taken out, and every surface's score (n,).

    A vertebra's score is the mean, over the others, of the trimmed Chamfer residual (mm) left after
    fitting it onto them by affine ICP (:func:`gnnreg.mesh.icp.fit_pose`, point-to-plane, the pose
    stage's fit): the non-affine shape difference the GNN would have to deform away. The paper
    takes the reference from "one training vertebra" without saying which; the medoid keeps it
    away from an atypical one (a random draw can be the least typical training vertebra)."""
    from gnnreg.mesh import icp

    pts = [np.asarray(s, dtype=np.float64) - np.asarray(s, dtype=np.float64).mean(axis=0) for s in surfaces]
    n = len(pts)
    if n < 2:
        return 0, np.zeros(n)
    residual = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i != j:
                residual[i, j] = icp.fit_pose(pts[i], pts[j], "affine", target_normals=normals[j], trim=trim,
                                              max_points=800, start_points=300).residual
    scores = residual.sum(axis=1) / (n - 1)
    return int(np.argmin(scores)), scores
