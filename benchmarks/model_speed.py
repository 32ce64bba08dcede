"""Forward time, training-step time, peak memory and a per-stage breakdown of a training step of
the CNN-GNN, for the cpu and paper profiles; optionally against an older checkout ("before").

Each measurement runs in its own subprocess so the peak memory (max RSS on CPU, max allocated on
GPU) is that run's alone. The input is a random crop of the profile's size and a reference-sized
icosphere-like closed mesh; the loss is the real ``compute_loss`` against a second mesh.

The stage breakdown wraps the pipeline's functions (U-Net, vertex normals, feature sampling, GNN
steps, every loss term, the nearest-neighbour search) with timers: "fwd" is their forward time
inside a real training step; "bwd" replays each recorded call on detached copies of its inputs and
times its backward alone. "data" times ``crop_item`` on a synthetic prepared sample (with the
rotation/scale augmentation); "fit step" is a step of a real Lightning ``Trainer.fit`` with the
profile's trainer settings (deterministic mode, logging, the loggers ``gnnreg fit`` uses) over
that batch, so "fit step - train step" is the framework's and logging's share.

    python benchmarks/model_speed.py                          # cpu (breakdown) and paper (forward)
    python benchmarks/model_speed.py --profiles cpu --crop 56 56 32
    python benchmarks/model_speed.py --profiles cpu --before /tmp/base13   # an old checkout
    python benchmarks/model_speed.py --device cuda --paper-train            # on a GPU

The U-Net's forward is also timed alone with its operation count (``unet_fwd_GFLOP``) and the rate
reached (``unet_GFLOPS``): the floor the architecture puts under the forward and the step.

With ``--before DIR`` (e.g. ``git worktree add /tmp/base HEAD~5``) the old and the current code
run alternately, ``--rounds`` times each, and every figure is the minimum over the rounds, so a
loaded machine slows both alike.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import inspect
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]

#: (stage, module, attribute): the functions timed by the breakdown, where the code has them.
STAGES = [
    ("U-Net", "gnnreg.model.unet", "ResidualUNet3D.forward"),
    ("pose stage: mask surface", "gnnreg.model.pose_stage", "PoseStage.predicted_targets"),
    ("pose stage: ICP", "gnnreg.model.pose_stage", "PoseStage.__call__"),
    ("normals (model)", "gnnreg.model.network", "batched_vertex_normals"),
    ("feature sampling", "gnnreg.model.network", "sample_features"),
    ("GNN steps", "gnnreg.model.deformation", "DeformationStep.forward"),
    ("loss: seg", "gnnreg.losses.composite", "bce_segmentation"),
    ("nearest neighbours", "gnnreg.losses.composite", "nearest_neighbours"),
    ("loss: chamfer", "gnnreg.losses.composite", "curvature_weighted_chamfer"),
    ("loss: part", "gnnreg.losses.composite", "part_chamfer"),
    ("loss: norm_inter", "gnnreg.losses.composite", "inter_normal_distance"),
    ("loss: norm_intra", "gnnreg.losses.composite", "intra_normal_consistency"),
    ("loss: edge", "gnnreg.losses.composite", "edge_length"),
    ("loss: disp", "gnnreg.losses.composite", "displacement_regularisation"),
]


def _profile(name: str) -> dict:
    try:
        from gnnreg.config_files import merged_config
    except ImportError:  # an older checkout: complete profiles
        cfg = yaml.safe_load((ROOT / "configs" / f"{name}.yaml").read_text())
    else:
        cfg = merged_config(ROOT / "configs" / f"{name}.yaml")
    return {"model": cfg["model"]["init_args"], "data": cfg["data"]["init_args"], "trainer": cfg["trainer"]}


def _reference_state(verts, faces, subregion, verts_world):
    try:
        from gnnreg.model.reference_state import ReferenceState
    except ImportError:  # older checkouts kept it in the LightningModule
        from gnnreg.lightning_module import ReferenceState
    try:
        return ReferenceState(verts, faces, verts_world=verts_world, subregion=subregion)
    except TypeError:  # an older checkout without sub-region labels
        return ReferenceState(verts, faces)


def _sectors(verts, n: int = 10):
    """Sub-region-like labels 1..n: equal angular sectors about the z axis."""
    import numpy as np

    angle = np.arctan2(verts[:, 1], verts[:, 0]) + np.pi
    return 1 + np.minimum((angle / (2 * np.pi) * n).astype(np.int64), n - 1)


def _setup(name: str, device: str, crop_override, overrides=()):
    import numpy as np
    import torch
    import trimesh

    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.mesh import frames

    cfg = _profile(name)
    for item in overrides:  # KEY=VALUE of the model section (dotted KEY: inside a part), the value read as YAML
        key, _, value = item.partition("=")
        *path, leaf = key.split(".")
        node = cfg["model"]
        for part in path:
            if not isinstance(node.get(part), dict):
                node[part] = {}
            node = node[part]
        node[leaf] = yaml.safe_load(value)
    crop = tuple(crop_override or cfg["data"]["crop_size"])
    spacing = float(cfg["data"]["spacing"])
    n_vertices = int(cfg["data"]["reference_vertices"]) or 1500
    accepted = inspect.signature(GNNRegModule).parameters  # an older checkout may lack newer keys
    kwargs = {k: v for k, v in cfg["model"].items() if k != "spacing_mm" and k in accepted}
    module = GNNRegModule(spacing_mm=spacing, **kwargs).to(device)
    module.crop_size = crop
    if hasattr(module, "pose_stage"):
        module.pose_stage.crop_size = crop
    # a closed mesh with about the reference's vertex count, ellipsoid of vertebral size
    sub = int(np.clip(np.round(np.log(max(n_vertices - 2, 10) / 10) / np.log(4)), 1, 6))
    sphere = trimesh.creation.icosphere(subdivisions=sub)
    half = frames.half_extent_mm(crop, spacing)
    verts = sphere.vertices * np.array([22.0, 17.0, 12.0]) / half
    module.reference = _reference_state(verts.astype(np.float32), sphere.faces, _sectors(verts),
                                        verts * half).to(device)
    gt = torch.as_tensor(sphere.vertices * np.array([24.0, 18.0, 13.0]) / half, dtype=torch.float32, device=device)
    gen = torch.Generator().manual_seed(0)
    image = torch.rand((1, 1, *crop), generator=gen).to(device)
    batch = {
        "image": image, "mask": (torch.rand((1, 1, *crop), generator=gen) > 0.5).float().to(device),
        "verts": [gt], "normals": [torch.nn.functional.normalize(gt, dim=-1)],
        "curvature": [torch.full((len(gt),), 0.1, device=device)],
        "subregion": [torch.as_tensor(_sectors(sphere.vertices), device=device)],
        # the training step's pose stage (pose_target: gt) fits each vertebra once, keyed by these
        "case": ["bench"], "vertebra": ["L1"],
        "model_to_world": torch.as_tensor(np.diag([half, half, half, 1.0])[None], device=device),
    }
    if getattr(getattr(module, "pose_stage", None), "enabled", False):
        # An untrained U-Net's mask is noise, and its surface's size swings with float rounding
        # (the marching cubes and ICP cost changes with a change of rounding only): the
        # inference pose stage fits the vertebra-sized ground-truth surface instead.
        # benchmarks/registration_speed.py times the marching cubes of real masks.
        surface = (gt.cpu().numpy(), batch["normals"][0].cpu().numpy())
        module.pose_stage.predicted_targets = lambda logits: [surface] * len(logits)
    return cfg, crop, spacing, module, batch, len(verts)


def _resolve(module_name: str, attr: str):
    try:
        owner = importlib.import_module(module_name)
    except ImportError:  # a stage an older checkout does not have
        return None, attr
    *path, leaf = attr.split(".")
    for part in path:
        owner = getattr(owner, part, None)
        if owner is None:
            return None, leaf
    return (owner, leaf) if hasattr(owner, leaf) else (None, leaf)


class StageTimer:
    """Wraps the functions of :data:`STAGES` to time them (forward) and record one call each for
    the backward replay."""

    def __init__(self, sync):
        self.sync, self.fwd, self.calls, self.record = sync, {}, {}, False
        self._undo = []
        for stage, module_name, attr in STAGES:
            owner, leaf = _resolve(module_name, attr)
            if owner is None:
                continue
            original = getattr(owner, leaf)
            setattr(owner, leaf, self._wrap(stage, original))
            self._undo.append((owner, leaf, original))

    def _wrap(self, stage, fn):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            self.sync()
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            self.sync()
            self.fwd[stage] = self.fwd.get(stage, 0.0) + time.perf_counter() - t
            if self.record:
                self.calls.setdefault(stage, []).append((fn, args, kwargs))
            return out

        return timed

    def restore(self):
        for owner, leaf, original in reversed(self._undo):
            setattr(owner, leaf, original)

    def backward_times(self) -> dict[str, float]:
        """Backward time per stage: each recorded call replayed on detached inputs (those that
        needed a gradient keep needing one) with a random cotangent on every output."""
        import torch

        def detach(x):
            if isinstance(x, torch.Tensor):
                return x.detach().requires_grad_(x.requires_grad)
            if isinstance(x, list | tuple):
                return type(x)(detach(y) for y in x)
            return x

        def tensors(x):
            if isinstance(x, torch.Tensor):
                yield x
            elif isinstance(x, list | tuple):
                for y in x:
                    yield from tensors(y)
            elif isinstance(x, dict):
                for y in x.values():
                    yield from tensors(y)

        out = {}
        for stage, calls in self.calls.items():
            total = 0.0
            for fn, args, kwargs in calls:
                args = detach(args)
                kwargs = {k: detach(v) for k, v in kwargs.items()}
                result = fn(*args, **kwargs)
                outs = [t for t in tensors(result) if t.requires_grad]
                if not outs:
                    continue
                grads = [torch.randn_like(t) for t in outs]
                self.sync()
                t = time.perf_counter()
                torch.autograd.backward(outs, grads)
                self.sync()
                total += time.perf_counter() - t
            out[stage] = total
        return out


def _data_time(crop, spacing, repeats: int) -> dict:
    """crop_item on a synthetic prepared sample (icosphere surface, random image), plain and with
    the rotation/scale augmentation."""
    import numpy as np
    import trimesh

    from data_modules.dataset import crop_item
    from data_modules.preprocess import VertebraSample

    margin = 4
    shape = tuple(c + 2 * margin for c in crop)
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=5)
    centre = (np.asarray(shape) - 1) / 2 * spacing
    sample = VertebraSample(
        case="bench", subject="bench", vertebra="L1", label=20,
        image=rng.random(shape, dtype=np.float32), mask=(rng.random(shape) > 0.5).astype(np.uint8),
        crop_to_world=np.diag([spacing, spacing, spacing, 1.0]), margin=margin,
        verts=sphere.vertices * 20 + centre, faces=sphere.faces, normals=sphere.vertex_normals,
        curvature=np.full(len(sphere.vertices), 0.05), subregion=None)
    from scipy.spatial.transform import Rotation

    augment = Rotation.from_rotvec(np.deg2rad([5.0, -3.0, 4.0])).as_matrix() * 1.05
    res = {}
    for key, kwargs in (("data", {"offset": np.array([1, -1, 2])}), ("data (augmented)", {"augment": augment})):
        crop_item(sample, crop, spacing, **kwargs)
        t = time.perf_counter()
        for _ in range(repeats):
            crop_item(sample, crop, spacing, **kwargs)
        res[key] = (time.perf_counter() - t) / repeats
    return res


def _fit_step_time(cfg, module, batch, steps: int) -> float:
    """Seconds per step of a real Lightning fit over the fixed batch, with the profile's trainer
    settings and the CSV + offline wandb loggers of ``gnnreg fit``."""
    import lightning as L
    import torch
    from lightning.pytorch.callbacks import Callback
    from lightning.pytorch.loggers import CSVLogger

    class Times(Callback):
        def __init__(self):
            self.t = []

        def on_train_batch_start(self, *a):
            self.t.append(time.perf_counter())

    class Repeat(torch.utils.data.Dataset):
        def __len__(self):
            return steps + 2

        def __getitem__(self, i):
            return i

    def collate(_):
        return batch

    tr = cfg["trainer"]
    with tempfile.TemporaryDirectory() as tmp:
        loggers = [CSVLogger(tmp, name="", version="")]
        with contextlib.suppress(ImportError):
            from lightning.pytorch.loggers import WandbLogger

            os.environ.setdefault("WANDB_MODE", "offline")
            os.environ.setdefault("WANDB_SILENT", "true")
            loggers.append(WandbLogger(save_dir=tmp, project="bench", name="bench"))
        times = Times()
        trainer = L.Trainer(accelerator="cpu" if batch["image"].device.type == "cpu" else "gpu", devices=1,
                            max_steps=steps + 2, deterministic=tr.get("deterministic", False),
                            log_every_n_steps=tr.get("log_every_n_steps", 50), logger=loggers,
                            callbacks=[times], enable_checkpointing=False, enable_model_summary=False,
                            enable_progress_bar=False, num_sanity_val_steps=0, default_root_dir=tmp)
        with contextlib.suppress(ImportError):  # what gnnreg fit sets after creating its Trainer
            from gnnreg.experiments.lightning_cli import torch_settings

            torch_settings()
        loader = torch.utils.data.DataLoader(Repeat(), batch_size=1, collate_fn=collate)
        module.setup = lambda stage: None  # the reference is set already
        trainer.fit(module, train_dataloaders=loader)
        for lg in loggers:
            with contextlib.suppress(Exception):
                lg.finalize("success")
        with contextlib.suppress(Exception):
            import wandb

            wandb.finish()
    dt = [b - a for a, b in zip(times.t[2:-1], times.t[3:], strict=True)]
    return min(dt) if dt else float("nan")


def _unet_rate(unet, image, sync, best, repeats: int) -> dict:
    """The U-Net's forward alone: its floating-point operations (torch's FlopCounterMode: 2 per
    multiply-add of the convolutions), its time and so the rate the hardware reached -- what
    bounds the forward and the step from below at the profile's architecture."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    def unet_forward():
        with torch.inference_mode():
            unet(image)
        sync()

    with FlopCounterMode(display=False) as counter:  # also the warm-up
        unet_forward()
    gflop = counter.get_total_flops() / 1e9
    t = best(unet_forward, repeats)
    return {"unet_fwd_GFLOP": gflop, "unet_forward_s": t, "unet_GFLOPS": gflop / t}


def run_one(name: str, device: str, repeats: int, crop_override=None, breakdown: bool = True,
            train: bool = True, fit_steps: int = 6, overrides=()) -> dict:
    import torch

    import gnnreg

    retained = False
    # what the gnnreg commands do first; an older checkout lacks it (and the editable install would
    # import the current checkout's module in its place)
    if (Path(gnnreg.__file__).parent / "runtime.py").is_file():
        from gnnreg.runtime import retain_freed_memory

        retained = retain_freed_memory()
    cfg, crop, spacing, module, batch, n_verts = _setup(name, device, crop_override, overrides)
    cuda = device.startswith("cuda")

    def sync():
        if cuda:
            torch.cuda.synchronize()

    opt = module.configure_optimizers()

    def forward():
        with torch.inference_mode():
            module(batch["image"])
        sync()

    def training_forward():
        try:  # the training path: the pose stage fits the ground truth (cached per vertebra)
            return module(batch["image"], module.reference, batch=batch)
        except TypeError:  # an older checkout without it
            return module(batch["image"])

    def train_step():
        out = training_forward()
        total, _, _ = module.compute_loss(batch, module.reference, out)
        opt.zero_grad()
        total.backward()
        opt.step()
        sync()

    def best(fn, n):
        times = []
        for _ in range(n):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return min(times)

    forward()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t_fwd = best(forward, repeats)
    fwd_peak = (torch.cuda.max_memory_allocated() / 2**30 if cuda
                else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)
    res = {"profile": name, "device": device, "crop": "x".join(map(str, crop)), "spacing_mm": spacing,
           "vertices": n_verts, "params": sum(p.numel() for p in module.parameters()), "forward_s": t_fwd,
           "forward_peak_GiB": fwd_peak, "torch_threads": torch.get_num_threads(),
           "malloc_retained": retained, "unet_precision": getattr(module.network.unet, "precision", "32")}
    res |= _unet_rate(module.network.unet, batch["image"], sync, best, repeats)
    if not train:
        return res
    train_step()  # warm-up
    res["train_step_s"] = best(train_step, repeats)
    res["peak_GiB"] = (torch.cuda.max_memory_allocated() / 2**30 if cuda
                       else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)
    if not breakdown:
        return res
    stages = {}
    for _ in range(repeats):
        timer = StageTimer(sync)
        try:
            timer.record = True
            out = training_forward()
            total, _, _ = module.compute_loss(batch, module.reference, out)
            timer.record = False
            sync()
            t = time.perf_counter()
            opt.zero_grad()
            total.backward()
            sync()
            t_bwd = time.perf_counter() - t
            t = time.perf_counter()
            opt.step()
            sync()
            t_opt = time.perf_counter() - t
            bwd = timer.backward_times()
        finally:
            timer.restore()
        row = {f"{s} fwd": v for s, v in timer.fwd.items()} | {f"{s} bwd": v for s, v in bwd.items()}
        row |= {"backward (whole graph)": t_bwd, "optimiser step": t_opt}
        for k, v in row.items():
            stages[k] = min(stages.get(k, v), v)
    stages |= _data_time(crop, spacing, repeats)
    stages["train step"] = res["train_step_s"]
    if not cuda and fit_steps > 0:
        stages["fit step (Lightning, logging, deterministic)"] = _fit_step_time(cfg, module, batch, fit_steps)
    res["stages"] = stages
    return res


def _run_subprocess(checkout: Path, args: list[str]) -> dict | None:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    res = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, cwd=checkout, env=env)
    if res.returncode != 0:
        print(f"{checkout}: {' '.join(args)} failed\n{res.stderr[-3000:]}", file=sys.stderr)
        return None
    return json.loads(res.stdout.strip().splitlines()[-1])


def _merge(rows: list[dict]) -> dict:
    """The minimum of every timing over the rounds (the least disturbed run)."""
    out = dict(rows[0])
    for r in rows[1:]:
        for k, v in r.items():
            if k == "stages":
                out[k] = {s: min(out[k].get(s, t), t) for s, t in v.items()}
            elif k.endswith("_s") or k.endswith("_GiB"):
                out[k] = min(out[k], v)
            elif k.endswith("_GFLOPS"):
                out[k] = max(out[k], v)
    return out


def _fmt(v) -> str:
    return f"{v:.3f}" if isinstance(v, float) else ("-" if v is None else str(v))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profiles", nargs="+", default=["cpu", "paper"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--crop", type=int, nargs=3, help="override the cpu profile's crop (voxels)")
    p.add_argument("--before", type=Path, help="an older checkout to time alternately with this one")
    p.add_argument("--rounds", type=int, default=2, help="alternating runs per checkout (with --before)")
    p.add_argument("--paper-train", action="store_true", help="also time a paper-size training step")
    p.add_argument("--fit-steps", type=int, default=6, help="Lightning fit steps timed (0: skip)")
    p.add_argument("--json", type=Path, help="also write the merged results here")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="override model settings of the profile, e.g. pose_stage.init_args.mode=none")
    p.add_argument("--one", help=argparse.SUPPRESS)
    p.add_argument("--no-train", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        crop = tuple(args.crop) if args.crop else None
        print(json.dumps(run_one(args.one, args.device, args.repeats, crop, breakdown=args.one != "paper",
                                 train=not args.no_train, fit_steps=args.fit_steps, overrides=args.set)))
        return
    checkouts = {"after": ROOT} | ({"before": args.before.resolve()} if args.before else {})
    results: dict[str, dict[str, list[dict]]] = {k: {} for k in checkouts}
    for name in args.profiles:
        paper_cpu = name == "paper" and args.device == "cpu"
        one = ["--one", name, "--device", args.device, "--repeats", str(1 if paper_cpu else args.repeats),
               "--fit-steps", str(args.fit_steps)] + (["--set", *args.set] if args.set else [])
        if args.crop and name != "paper":
            one += ["--crop", *map(str, args.crop)]
        if name == "paper" and not args.paper_train:
            one.append("--no-train")
        for _ in range(args.rounds if args.before else 1):
            for label, checkout in reversed(checkouts.items()):
                row = _run_subprocess(checkout, one)
                if row is not None:
                    results[label].setdefault(name, []).append(row)
    merged = {label: {n: _merge(rows) for n, rows in prof.items()} for label, prof in results.items()}
    if args.json:
        args.json.write_text(json.dumps(merged, indent=1))
    header = ["profile", "device", "crop", "spacing_mm", "vertices", "params", "forward_s", "forward_peak_GiB",
              "train_step_s", "peak_GiB", "unet_fwd_GFLOP", "unet_forward_s", "unet_GFLOPS", "unet_precision",
              "malloc_retained"]
    print("| code | " + " | ".join(header) + " |")
    print("|---|" + "---|" * len(header))
    for label, prof in merged.items():
        for r in prof.values():
            print(f"| {label} | " + " | ".join(_fmt(r.get(h)) for h in header) + " |")
    for name in args.profiles:
        rows = {label: merged[label].get(name, {}).get("stages") for label in checkouts}
        if not any(rows.values()):
            continue
        keys = list(dict.fromkeys(k for r in rows.values() if r for k in r))
        print(f"\nstage breakdown, {name} profile, seconds per training step ({args.device}, "
              f"torch threads {merged['after'].get(name, {}).get('torch_threads')}):")
        print("| stage | " + " | ".join(checkouts) + " |")
        print("|---|" + "---|" * len(checkouts))
        for k in keys:
            print(f"| {k} | " + " | ".join(_fmt((rows[label] or {}).get(k)) for label in checkouts) + " |")


if __name__ == "__main__":
    main()
