"""Forward time, training-step time and peak memory of the CNN-GNN for the cpu and paper profiles.

Each profile runs in its own subprocess so the peak memory (max RSS on CPU, max allocated on GPU)
is that profile's alone. The input is a random crop of the profile's size and a reference-sized
icosphere-like closed mesh; the loss is the real CompositeLoss against a second mesh.

    python benchmarks/model_speed.py                  # both profiles on this machine
    python benchmarks/model_speed.py --profiles cpu   # one
    python benchmarks/model_speed.py --device cuda    # on a GPU
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _profile(name: str) -> dict:
    cfg = yaml.safe_load((ROOT / "configs" / f"{name}.yaml").read_text())
    return {"model": cfg["model"]["init_args"], "data": cfg["data"]["init_args"]}


def run_one(name: str, device: str, repeats: int) -> dict:
    import numpy as np
    import torch
    import trimesh

    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.mesh import frames
    from gnnreg.model.reference import ReferenceState

    cfg = _profile(name)
    crop = tuple(cfg["data"]["crop_size"])
    spacing = float(cfg["data"]["spacing"])
    n_vertices = int(cfg["data"]["reference_vertices"]) or 1500
    kwargs = {k: v for k, v in cfg["model"].items() if k != "spacing_mm"}
    module = GNNRegModule(spacing_mm=spacing, **kwargs).to(device)
    # a closed mesh with about the reference's vertex count, ellipsoid of vertebral size
    sub = int(np.clip(np.round(np.log(max(n_vertices - 2, 10) / 10) / np.log(4)), 1, 6))
    sphere = trimesh.creation.icosphere(subdivisions=sub)
    half = frames.half_extent_mm(crop, spacing)
    verts = sphere.vertices * np.array([22.0, 17.0, 12.0]) / half
    module.reference = ReferenceState(verts.astype(np.float32), sphere.faces).to(device)
    gt = torch.as_tensor(sphere.vertices * np.array([24.0, 18.0, 13.0]) / half, dtype=torch.float32, device=device)
    batch = {
        "image": torch.rand(1, 1, *crop, device=device), "mask": (torch.rand(1, 1, *crop, device=device) > 0.5).float(),
        "verts": [gt], "normals": [torch.nn.functional.normalize(gt, dim=-1)],
        "curvature": [torch.full((len(gt),), 0.1, device=device)],
    }
    opt = module.configure_optimizers()
    cuda = device.startswith("cuda")

    def sync():
        if cuda:
            torch.cuda.synchronize()

    def forward():
        with torch.no_grad():
            module(batch["image"])
        sync()

    def train_step():
        out = module(batch["image"])
        total, _, _ = module.compute_loss(batch, module.reference, out)
        opt.zero_grad()
        total.backward()
        opt.step()
        sync()

    forward()
    train_step()  # warm-up
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t = time.perf_counter()
    for _ in range(repeats):
        forward()
    t_fwd = (time.perf_counter() - t) / repeats
    t = time.perf_counter()
    for _ in range(repeats):
        train_step()
    t_step = (time.perf_counter() - t) / repeats
    peak = (torch.cuda.max_memory_allocated() / 2**30 if cuda
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)
    params = sum(p.numel() for p in module.parameters())
    return {"profile": name, "device": device, "crop": "x".join(map(str, crop)), "spacing_mm": spacing,
            "vertices": len(verts), "params": params, "forward_s": t_fwd, "train_step_s": t_step,
            "peak_GiB": peak, "torch_threads": torch.get_num_threads()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profiles", nargs="+", default=["cpu", "paper"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--one", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one, args.device, args.repeats)))
        return
    rows = []
    for name in args.profiles:
        repeats = args.repeats if name != "paper" or args.device != "cpu" else 1
        res = subprocess.run([sys.executable, __file__, "--one", name, "--device", args.device,
                              "--repeats", str(repeats)], capture_output=True, text=True)
        if res.returncode != 0:
            print(f"{name}: failed\n{res.stderr[-2000:]}", file=sys.stderr)
            continue
        rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
    header = ["profile", "device", "crop", "spacing_mm", "vertices", "params", "forward_s", "train_step_s", "peak_GiB"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(f"{r[h]:.3f}" if isinstance(r[h], float) else str(r[h]) for h in header) + " |")


if __name__ == "__main__":
    main()
