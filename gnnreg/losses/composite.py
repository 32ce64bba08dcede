"""The paper's total training loss (Section 3):

    L = lambda_seg(t) L_seg + lambda_delay(t) ( lambda_chamfer L_chamfer + lambda_norm,inter L_norm,inter
        + lambda_norm,intra L_norm,intra + lambda_edge(t) L_edge + lambda_disp L_disp ).

The paper gives the schedules but no constants; the defaults are Vox2Cortex's (its white-surface
weights, for meshes in a frame of about [-1, 1] like our model frame): chamfer 1.0, normal
(cosine) 0.01, normal consistency 0.001, edge 5.0, Laplacian 0.1 (here the displacement
regulariser), voxel loss 1.0.

Our addition (off by default): ``+ lambda_part L_part`` inside the bracket, the
part-aware Chamfer of :func:`gnnreg.losses.chamfer.part_chamfer`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from gnnreg.losses.chamfer import check_points, curvature_weighted_chamfer, nearest_neighbours, part_chamfer
from gnnreg.losses.displacement import WEIGHTINGS, displacement_regularisation
from gnnreg.losses.edge import edge_length
from gnnreg.losses.normals import inter_normal_distance, intra_normal_consistency
from gnnreg.losses.schedules import PAPER_DELAY, PAPER_EDGE, PAPER_SEG, Schedule
from gnnreg.losses.segmentation import bce_segmentation
from gnnreg.mesh.topology import face_pairs as make_face_pairs
from gnnreg.mesh.topology import unique_edges
from gnnreg.parts import Part

MESH_TERMS = ("chamfer", "part", "norm_inter", "norm_intra", "edge", "disp")
STEP_REDUCTIONS = ("sum", "mean")


class LossNaNError(ValueError):
    """A loss term is NaN or infinite; names the term, the deformation step and the training step."""

    def __init__(self, term: str, deformation_step: int | None, training_step: int, value: float):
        where = "voxel segmentation" if deformation_step is None else f"deformation step {deformation_step}"
        super().__init__(f"loss term '{term}' is {value} at {where} (training step t={training_step})")
        self.term, self.deformation_step, self.training_step = term, deformation_step, training_step


def _check_finite(terms: dict[str, torch.Tensor], deformation_step: int | None, training_step: int) -> None:
    values = torch.stack([v.detach() for v in terms.values()])
    if not bool(torch.isfinite(values).all()):
        name, value = next((k, v) for k, v in terms.items() if not bool(torch.isfinite(v)))
        raise LossNaNError(name, deformation_step, training_step, float(value))


class CompositeLoss(Part, torch.nn.Module):
    """The paper's composite loss with its schedules and the ablation switches.

    Args:
        lambda_seg, lambda_chamfer, lambda_norm_inter, lambda_norm_intra, lambda_edge, lambda_disp:
            constant factors (Vox2Cortex defaults, see module docstring). The weight of L_seg is
            ``lambda_seg * seg_schedule(t)``, that of L_edge ``lambda_edge * edge_schedule(t)``.
        seg_schedule, delay_schedule, edge_schedule: :class:`Schedule` fields as a dict (e.g.
            ``{"kind": "decay", "center": 10000, "scale": 1000}``) or a number for a constant;
            None = the paper's (decay 10000/1000, delay 3000/1, decay 10000/1000). A constant makes
            the "Constant lambda_vox" / "Constant lambda_edge" ablations.
        displacement_weighting: ``"inverse_length"`` (paper) or ``"uniform"`` ("Laplacian" ablation).
        use_curvature: False -> classical Chamfer, weights k = 1 ("Classical chamfer" ablation).
        disp_reg: False -> no displacement regulariser ("w/o disp. reg."): not computed, weight 0.
        lambda_part: weight of the part-aware Chamfer (:func:`gnnreg.losses.chamfer.part_chamfer`,
            our addition, not in the paper): 0 (default) = the paper's loss, the term not computed;
            > 0 needs per-vertex sub-region labels of the reference and the ground truth.
        step_reduction: how mesh terms combine over deformation steps: ``"sum"`` (Vox2Cortex, default)
            or ``"mean"``.
        detach_disp_weights: stop gradients through the inverse-length weights (see
            :func:`displacement_regularisation`).
        kappa_max: the cap of the curvature weights, ``kappa = min(1 + |mean curvature|, kappa_max)``
            (:func:`gnnreg.mesh.curvature.curvature_weights`), computed by the caller.
        lambda_target: weight of the landmark term (:class:`gnnreg.losses.target.TargetTerm`, our
            addition, added by the caller, which holds the reference and its Phi); 0 = the paper's loss.
    """

    def __init__(
        self,
        lambda_seg: float = 1.0,
        lambda_chamfer: float = 1.0,
        lambda_norm_inter: float = 0.01,
        lambda_norm_intra: float = 0.001,
        lambda_edge: float = 5.0,
        lambda_disp: float = 0.1,
        seg_schedule: dict | float | None = None,
        delay_schedule: dict | float | None = None,
        edge_schedule: dict | float | None = None,
        displacement_weighting: str = "inverse_length",
        use_curvature: bool = True,
        disp_reg: bool = True,
        step_reduction: str = "sum",
        detach_disp_weights: bool = True,
        lambda_part: float = 0.0,
        kappa_max: float = 5.0,
        lambda_target: float = 0.0,
    ):
        super().__init__()
        if displacement_weighting not in WEIGHTINGS:
            raise ValueError(
                f"displacement_weighting: expected one of {WEIGHTINGS}, got {displacement_weighting!r}"
            )
        if step_reduction not in STEP_REDUCTIONS:
            raise ValueError(f"step_reduction: expected one of {STEP_REDUCTIONS}, got {step_reduction!r}")
        self.lambdas = {
            "seg": float(lambda_seg),
            "chamfer": float(lambda_chamfer),
            "norm_inter": float(lambda_norm_inter),
            "norm_intra": float(lambda_norm_intra),
            "edge": float(lambda_edge),
            "disp": float(lambda_disp),
            "part": float(lambda_part),
        }
        self.seg_schedule = (
            PAPER_SEG if seg_schedule is None else Schedule.from_config(seg_schedule, "seg_schedule")
        )
        self.delay_schedule = (
            PAPER_DELAY if delay_schedule is None else Schedule.from_config(delay_schedule, "delay_schedule")
        )
        self.edge_schedule = (
            PAPER_EDGE if edge_schedule is None else Schedule.from_config(edge_schedule, "edge_schedule")
        )
        self.displacement_weighting = displacement_weighting
        self.use_curvature = use_curvature
        self.disp_reg = disp_reg
        self.step_reduction = step_reduction
        self.detach_disp_weights = detach_disp_weights
        self.kappa_max = float(kappa_max)
        self.lambda_target = float(lambda_target)

    def weights(self, step: int) -> dict[str, float]:
        """The factors of the total loss at training step t: ``seg`` and ``delay`` multiply L_seg and
        the bracket; the mesh-term keys multiply their term inside the bracket."""
        return {
            "seg": self.lambdas["seg"] * self.seg_schedule(step),
            "delay": self.delay_schedule(step),
            "chamfer": self.lambdas["chamfer"],
            "norm_inter": self.lambdas["norm_inter"],
            "norm_intra": self.lambdas["norm_intra"],
            "edge": self.lambdas["edge"] * self.edge_schedule(step),
            "disp": self.lambdas["disp"] if self.disp_reg else 0.0,
            "part": self.lambdas["part"],
        }

    def mesh_terms(
        self,
        verts: torch.Tensor,
        faces: torch.Tensor,
        edges: torch.Tensor,
        face_pairs: torch.Tensor,
        displacements: torch.Tensor | None,
        gt_verts: torch.Tensor,
        gt_normals: torch.Tensor,
        gt_weights: torch.Tensor | None,
        pred_labels: torch.Tensor | None = None,
        gt_labels: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Mesh loss terms of one deformation step (``disp`` only when ``displacements`` is given,
        ``part`` only when ``lambda_part > 0``, from the sub-region labels)."""
        nearest = nearest_neighbours(verts, gt_verts)
        kappa = gt_weights if self.use_curvature else torch.ones_like(gt_verts[..., 0])
        if kappa is None:
            raise ValueError(
                "gt_weights: required when use_curvature=True (use_curvature=False gives classical Chamfer)"
            )
        terms = {
            "chamfer": curvature_weighted_chamfer(verts, gt_verts, kappa, nearest=nearest),
            "norm_inter": inter_normal_distance(verts, faces, gt_verts, gt_normals, nearest=nearest),
            "norm_intra": intra_normal_consistency(verts, faces, face_pairs),
            "edge": edge_length(verts, edges),
        }
        if self.lambdas["part"] > 0:
            if pred_labels is None or gt_labels is None:
                raise ValueError("lambda_part > 0 (part-aware Chamfer) needs sub-region labels of the reference "
                                 "mesh (pred_labels) and of every training vertebra (gt_labels: a sub-region map "
                                 "per case)")
            if verts.ndim == 2:
                terms["part"] = part_chamfer(verts, pred_labels, gt_verts, gt_labels, kappa)
            else:
                terms["part"] = torch.stack([part_chamfer(verts[b], pred_labels, gt_verts[b], gt_labels[b], kappa[b])
                                             for b in range(verts.shape[0])]).mean()
        if displacements is not None:
            terms["disp"] = displacement_regularisation(
                displacements, verts, edges, self.displacement_weighting, self.detach_disp_weights
            )
        return terms

    def forward(
        self,
        step: int,
        seg_logits: torch.Tensor,
        seg_target: torch.Tensor,
        meshes: Sequence[torch.Tensor],
        faces: torch.Tensor,
        edges: torch.Tensor | None,
        face_pairs: torch.Tensor | None,
        displacements: torch.Tensor | Sequence[torch.Tensor] | None,
        gt_verts: torch.Tensor | Sequence[torch.Tensor],
        gt_normals: torch.Tensor | Sequence[torch.Tensor],
        gt_weights: torch.Tensor | Sequence[torch.Tensor] | None = None,
        pred_labels: torch.Tensor | None = None,
        gt_labels: torch.Tensor | Sequence[torch.Tensor] | None = None,
        seg_known: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, float]]:
        """Total loss at training step ``step``.

        Args:
            step: training step t for the schedules.
            seg_logits, seg_target: voxel logits and binary mask of the same shape.
            meshes: the predicted vertices after every deformation step, each (V, 3) or (B, V, 3);
                every mesh term is evaluated at every step and the steps are combined by
                ``step_reduction`` (sum by default, as Vox2Cortex).
            faces: (F, 3) faces of the reference topology, shared by all steps and samples.
            edges, face_pairs: precomputed ``topology.unique_edges`` / ``topology.face_pairs``
                (None -> computed from ``faces``).
            displacements: either one tensor per step (the step's displacement, regularised with
                the weights of that step's mesh) or a single tensor, the total displacement D_p
                (reference -> target), regularised once with the weights of the final mesh.
                May be None only when ``disp_reg=False``.
            gt_verts, gt_normals, gt_weights: ground-truth vertices, normals and curvature weights
                k(u | k_max), each (U, 3)/(U,) or batched (B, U, 3)/(B, U); or, when the samples'
                vertex counts differ, lists of B unbatched tensors (the mesh terms are then
                averaged over the samples). ``gt_weights`` may be None only if ``use_curvature=False``.
            pred_labels, gt_labels: sub-region ids of the reference's vertices (V,) and of the
                ground truth's (like ``gt_weights``); only read when ``lambda_part > 0``.
            seg_known: optional (like ``seg_target``) 1 where the ground-truth mask is known
                (inside the scan); L_seg then averages over those voxels only.

        Returns:
            ``(total, terms, weights)``: the scalar loss; the unweighted terms (``seg`` and the
            step-reduced mesh terms); the factors from :meth:`weights`.

        Raises:
            LossNaNError: a term is NaN/inf (message names the term, deformation step and t).
        """
        if len(meshes) == 0:
            raise ValueError("meshes: expected the predicted vertices of at least one deformation step")
        for s, verts in enumerate(meshes):
            check_points(f"meshes[{s}]", verts)
        if self.disp_reg and displacements is None:
            raise ValueError("displacements: required when disp_reg=True")
        n_steps = len(meshes)
        if isinstance(displacements, torch.Tensor) or displacements is None:
            step_disp = [None] * (n_steps - 1) + [displacements]
        elif len(displacements) == n_steps:
            step_disp = list(displacements)
        else:
            raise ValueError(
                f"displacements: expected one tensor (total D_p) or one per step ({n_steps}), "
                f"got {len(displacements)}"
            )
        if not self.disp_reg:
            step_disp = [None] * n_steps
        edges = unique_edges(faces) if edges is None else edges
        face_pairs = make_face_pairs(faces) if face_pairs is None else face_pairs

        seg = {"seg": bce_segmentation(seg_logits, seg_target, seg_known)}
        _check_finite(seg, None, step)
        per_step: dict[str, list[torch.Tensor]] = {}
        for s, verts in enumerate(meshes):
            terms = self._sample_mean(
                verts, faces, edges, face_pairs, step_disp[s], gt_verts, gt_normals, gt_weights,
                pred_labels, gt_labels,
            )
            _check_finite(terms, s, step)
            for name, value in terms.items():
                per_step.setdefault(name, []).append(value)
        reduce = torch.sum if self.step_reduction == "sum" else torch.mean
        terms = seg | {name: reduce(torch.stack(values)) for name, values in per_step.items()}

        w = self.weights(step)
        bracket = sum(w[name] * terms[name] for name in MESH_TERMS if name in terms)
        total = w["seg"] * terms["seg"] + w["delay"] * bracket
        return total, terms, w

    def _sample_mean(self, verts, faces, edges, face_pairs, disp, gt_verts, gt_normals, gt_weights,
                     pred_labels=None, gt_labels=None):
        """Mesh terms of one step; with per-sample ground-truth lists, the mean over the samples."""
        if not any(isinstance(x, list | tuple) for x in (gt_verts, gt_normals, gt_weights)):
            return self.mesh_terms(verts, faces, edges, face_pairs, disp, gt_verts, gt_normals, gt_weights,
                                   pred_labels, gt_labels)
        n = len(gt_verts)
        if (
            verts.ndim != 3
            or verts.shape[0] != n
            or len(gt_normals) != n
            or (gt_weights is not None and len(gt_weights) != n)
        ):
            raise ValueError(
                f"gt_verts/gt_normals/gt_weights given per sample need batched meshes (B, V, 3) and B of "
                f"each; got meshes {tuple(verts.shape)}, {n} gt_verts, {len(gt_normals)} gt_normals"
            )
        samples = [
            self.mesh_terms(
                verts[b],
                faces,
                edges,
                face_pairs,
                None if disp is None else disp[b],
                gt_verts[b],
                gt_normals[b],
                None if gt_weights is None else gt_weights[b],
                pred_labels,
                None if gt_labels is None else gt_labels[b],
            )
            for b in range(n)
        ]
        return {name: torch.stack([t[name] for t in samples]).mean() for name in samples[0]}
