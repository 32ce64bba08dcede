"""The losses of a fixed, seeded batch stay what they were before the throughput work (issue 13).

``seeded_batch_losses`` builds a small CNN-GNN with seeded weights (the zero-initialised
displacement heads re-drawn, so every deformation step moves the mesh), a seeded two-sample batch
whose ground-truth meshes have different vertex counts (the per-sample path of the loss), and
evaluates ``GNNRegModule.compute_loss`` at a training step where every schedule is active. The
expected values in ``data/seeded_batch_losses.json`` were computed by this function at commit
76cc4af, before any optimisation; regenerate them only for an intended change of a loss:

    python tests/test_loss_regression.py > tests/data/seeded_batch_losses.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

EXPECTED = Path(__file__).with_name("data") / "seeded_batch_losses.json"
STEP = 100  # cpu-profile schedules: delay, voxel and edge weights all well inside (0, 1)


def _reference_state(verts, faces):
    try:
        from gnnreg.model.reference_state import ReferenceState
    except ImportError:  # older checkouts kept it in the LightningModule
        from gnnreg.lightning_module import ReferenceState
    return ReferenceState(verts, faces)


def seeded_batch_losses() -> dict[str, float]:
    """Loss terms, total and gradient norms of the fixed batch (see the module docstring)."""
    import trimesh

    from gnnreg.lightning_module import GNNRegModule

    class AtStep(GNNRegModule):  # compute_loss reads t from the trainer; none is attached here
        global_step = STEP

    torch.manual_seed(0)
    module = AtStep(
        encoder_channels=[4, 8, 8], gnn_hidden=8, gnn_layers_per_step=2, steps=3, alphas=[-4.0, 0.0, 4.0],
        spacing_mm=2.0, delay_schedule={"kind": "delay", "center": 60, "scale": 1},
        seg_schedule={"kind": "decay", "center": 400, "scale": 40},
        edge_schedule={"kind": "decay", "center": 400, "scale": 40},
    )
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for step in module.network.steps:
            for lin in (step.displacement_head.lin0, step.displacement_head.lin1):
                lin.weight.copy_(0.3 * torch.randn(lin.weight.shape, generator=gen))
                lin.bias.copy_(0.02 * torch.randn(lin.bias.shape, generator=gen))
    rng = np.random.default_rng(2)
    ref = trimesh.creation.icosphere(subdivisions=2)
    reference = _reference_state((ref.vertices * [0.6, 0.5, 0.4]).astype(np.float32), ref.faces)
    verts, normals, curvature = [], [], []
    for sub, scale in ((2, [0.65, 0.45, 0.42]), (3, [0.55, 0.52, 0.38])):
        gt = trimesh.creation.icosphere(subdivisions=sub)
        v = gt.vertices * scale + rng.normal(0, 0.01, gt.vertices.shape)
        verts.append(torch.as_tensor(v, dtype=torch.float32))
        n = torch.tensor(np.array(gt.vertex_normals), dtype=torch.float32)
        normals.append(torch.nn.functional.normalize(n, dim=-1))
        curvature.append(torch.as_tensor(rng.uniform(-3, 3, len(v)), dtype=torch.float32))
    image = torch.rand((2, 1, 20, 16, 12), generator=gen)
    batch = {"image": image, "mask": (torch.rand(image.shape, generator=gen) > 0.6).float(),
             "verts": verts, "normals": normals, "curvature": curvature}
    module.reference = reference
    out = module(batch["image"])
    total, terms, _ = module.compute_loss(batch, reference, out)
    total.backward()
    unet = torch.sqrt(sum((p.grad**2).sum() for p in module.network.unet.parameters() if p.grad is not None))
    gnn = torch.sqrt(sum((p.grad**2).sum() for p in module.network.steps.parameters() if p.grad is not None))
    values = {name: float(v.detach()) for name, v in terms.items()}
    values |= {"total": float(total.detach()), "grad_norm_unet": float(unet), "grad_norm_gnn": float(gnn),
               "final_vertex_sum": float(out["meshes"][-1].detach().abs().sum())}
    return values


def test_seeded_batch_losses_unchanged():
    """Every loss term, the total and the gradient norms match the values recorded before the
    optimisations, to 1e-5 (relative)."""
    expected = json.loads(EXPECTED.read_text())
    got = seeded_batch_losses()
    assert set(got) == set(expected)
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, rel=1e-5, abs=1e-8), name


if __name__ == "__main__":
    json.dump(seeded_batch_losses(), sys.stdout, indent=2, sort_keys=True)
    print()
