"""The landmark term (our addition, not in the paper): the reference's target points carried by Phi
onto the predicted mesh against each training vertebra's own targets (the sub-region centroids,
Sec. 3), in the model frame:

``L_target = 1/K sum_k || sum_j lam_kj v_pred[c_kj] - t_k ||^2``,

with the corners ``c`` and barycentric coordinates ``lam`` of each reference target in the
reference's tetrahedralisation (fixed, so Phi is linear in ``v_pred``). It trains with the labels the
evaluation measures: the sub-region maps of the training data."""

from __future__ import annotations

import torch

from gnnreg.mesh.frames import apply_affine
from gnnreg.registration.interpolator import PiecewiseLinearInterpolator

__all__ = ["TargetTerm"]


class TargetTerm:
    """``L_target`` of a batch; keeps each reference's corners and weights (they depend on the
    reference mesh alone)."""

    def __init__(self):
        self._weights: dict[int, tuple] = {}

    def __call__(self, batch: dict, ref, verts: torch.Tensor, triangulation) -> torch.Tensor:
        """``ref``: the :class:`gnnreg.model.reference_state.ReferenceState` deformed into ``verts``
        (B, V, 3, model frame); ``triangulation``: the piecewise linear Phi's basis of the reference's
        world vertices (:meth:`gnnreg.registration.phi.Phi.basis`)."""
        if ref.targets_world is None or "targets" not in batch:
            raise ValueError("lambda_target > 0 needs target points (sub-region maps) on the reference and on "
                             "every training vertebra")
        key = id(ref)
        if key not in self._weights:
            phi = PiecewiseLinearInterpolator(ref.verts_world, ref.verts_world, triangulation=triangulation)
            corners, lam, inside = phi.barycentric_weights(ref.targets_world)
            self._weights[key] = (torch.as_tensor(corners), torch.as_tensor(lam, dtype=verts.dtype), inside)
        corners, lam, inside = self._weights[key]
        losses = []
        for b in range(verts.shape[0]):
            names = list(batch["target_names"][b])
            rows = [(k, names.index(n)) for k, n in enumerate(ref.target_names) if inside[k] and n in names]
            if not rows:
                continue
            k_ref, k_item = (torch.as_tensor(r) for r in zip(*rows, strict=True))
            carried = (lam[k_ref, :, None].to(verts.device) * verts[b][corners[k_ref].to(verts.device)]).sum(1)
            w2m = torch.linalg.inv(batch["model_to_world"][b].double())
            truth = batch["targets"][b][k_item].double().to(w2m.device)
            truth = apply_affine(w2m, truth).to(verts.dtype).to(verts.device)
            losses.append((carried - truth).square().sum(-1).mean())
        if not losses:
            raise ValueError("lambda_target > 0: no training vertebra shares a target with the reference")
        return torch.stack(losses).mean()
