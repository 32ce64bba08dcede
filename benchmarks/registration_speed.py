"""Registration cost per method: time per pair and peak memory, and the wall time to register all
ordered pairs of N test vertebrae (N = 5, 10, 20).

"Ours" needs N network passes and then N^2 interpolators (Phi over the deformed meshes); NiftyReg
needs N^2 reg_f3d runs; VoxelMorph N^2 forward passes; Affine ICP N surfaces and N^2 ICP fits.
"Ours" is timed as the paper's method (pose stage ``none``, no fit); the classical pose stage
and the fit onto the U-Net's mask (``predicted_fit``) it may add are timed on their own per
vertebra: marching cubes of the mask plus the ICP, and the grown mask's surface plus the fit,
which is what a trained model adds to each network pass. Network weights do not change the cost, so
untrained models with the profile's architecture are timed on real prepared phantom crops.

    python benchmarks/registration_speed.py --data data/phantoms [--profile cpu] [--n 5 10 20]

NiftyReg all-pairs times above ``--niftyreg-max-pairs`` registrations are extrapolated from the
measured per-pair mean (marked "est.").
"""

from __future__ import annotations

import argparse
import itertools
import json
import resource
import time
from pathlib import Path
from statistics import median_high

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def main() -> None:
    import torch

    from data_modules.config import build_datamodule
    from gnnreg.baselines.methods import NiftyRegMethod
    from gnnreg.baselines.voxelmorph import VoxelMorphModule
    from gnnreg.config_files import merged_config
    from gnnreg.lightning_module import GNNRegModule
    from gnnreg.model.pose_stage import PoseStage, surface_from_logits
    from gnnreg.model.surface_fit import SurfaceFit
    from gnnreg.registration.affine_icp import AffineICPMethod
    from gnnreg.registration.ours import GNNRegMethod

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/phantoms")
    p.add_argument("--profile", default="cpu")
    p.add_argument("--n", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--niftyreg-max-pairs", type=int, default=20)
    p.add_argument("--skip-niftyreg", action="store_true")
    p.add_argument("--skip-voxelmorph", action="store_true",
                   help="leave VoxelMorph out (its reg_aladin pre-alignment of every pair is most of the run)")
    p.add_argument("--cache-dir", help="the prepared-data cache (default: the profile's)")
    p.add_argument("--device", default="cpu", help="where the networks run (cpu, cuda)")
    p.add_argument("--json", type=Path, help="also write the table's rows here")
    args = p.parse_args()
    config = ROOT / "configs" / f"{args.profile}.yaml"
    cfg = merged_config(config)
    cache = ["--data.cache_dir", args.cache_dir] if args.cache_dir else []
    dm = build_datamodule(["--config", str(config), "--data.root", args.data, "--data.split",
                           "{train: 0.1, test: 0.9}", *cache], "benchmark", "")
    dm.prepare_data(progress=False)
    dm.setup()
    ds = dm.dataset_for("test")
    n_max = min(max(args.n), len(ds))
    items = [ds[i] for i in range(n_max)]
    spacing = dm.preprocess.spacing
    model = cfg["model"]["init_args"]
    ours = GNNRegModule(spacing_mm=spacing, **{k: v for k, v in model.items()
                                               if k not in ("spacing_mm", "pose_stage", "predicted_fit")})
    ours.set_data(dm)
    vxm_cfg = yaml.safe_load((ROOT / "configs" / "baselines" / "voxelmorph_bce_ssd.yaml").read_text())
    vxm = VoxelMorphModule(spacing_mm=spacing, **vxm_cfg["model"]["init_args"])
    vxm.set_data(dm)
    ours.to(args.device)
    vxm.to(args.device)
    methods = {"Ours": GNNRegMethod(ours, dm.preprocess.crop_size, spacing)}
    if not args.skip_voxelmorph:
        methods["VoxelMorph"] = vxm.registration_method(dm)
    ref = dm.reference_mesh
    methods["Affine ICP (GT masks)"] = AffineICPMethod(ref.verts, ref.faces, dm.preprocess.crop_size, spacing, "gt")
    if not args.skip_niftyreg:
        methods["NiftyReg-SSD"] = NiftyRegMethod.from_datamodule(dm)
    print(f"profile {args.profile}: crop {tuple(dm.preprocess.crop_size)} at {spacing} mm, "
          f"{len(dm.reference_mesh.verts)} reference vertices, torch threads {torch.get_num_threads()}")
    rows = []
    for name, method in methods.items():
        rss0 = _rss_gib()
        per_pair, totals = [], {}
        for n in sorted(args.n):
            if n > n_max:
                continue
            pairs = list(itertools.permutations(range(n), 2))
            if name == "Ours":
                method._cache.clear()
                method._bases.clear()
                t = time.perf_counter()
                for i, j in pairs:
                    method.pairwise(items[i], items[j])(items[i]["targets"].double().numpy())
                totals[n] = (time.perf_counter() - t, False)
                per_pair.append(totals[n][0] / len(pairs))
                continue
            limit = args.niftyreg_max_pairs if name.startswith("NiftyReg") else len(pairs)
            t = time.perf_counter()
            for i, j in pairs[:limit]:
                method.pairwise(items[i], items[j])(items[i]["targets"].double().numpy())
            elapsed = time.perf_counter() - t
            mean = elapsed / min(limit, len(pairs))
            per_pair.append(mean)
            totals[n] = (mean * len(pairs), limit < len(pairs))
        rows.append((name, min(per_pair), _rss_gib(), rss0, totals))
    # the pose stage per vertebra: the mask's surface (marching cubes) + ICP, as in a network pass
    mode = ((model.get("pose_stage") or {}).get("init_args") or {}).get("mode", "none")
    stage = PoseStage(mode if mode != "none" else "affine").set_geometry(dm.preprocess.crop_size, spacing)
    ref_model = ours.reference.verts_model
    pose_times, surface_times = [], []
    for item in items:
        logits = item["mask"][0].numpy() * 2.0 - 1.0
        t = time.perf_counter()
        surface = surface_from_logits(logits, dm.preprocess.crop_size, spacing)
        surface_times.append(time.perf_counter() - t)
        stage(ref_model, [surface])
        pose_times.append(time.perf_counter() - t)
    # the fit onto the U-Net's mask per vertebra (the profile's predicted_fit, on even if the profile
    # has it off): the grown mask's surface + the fit of the reference mesh onto it; Ours' own
    # timing above is done, so its module takes the fit now
    fit_args = (model.get("predicted_fit") or {}).get("init_args") or {}
    ours.predicted_fit = SurfaceFit(**{"iterations": 5, **fit_args})
    fit_times = []
    for item in items:
        logits = torch.from_numpy(item["mask"][0].numpy() * 2.0 - 1.0)[None, None]
        t = time.perf_counter()
        ours.fit_final(ref_model[None], logits, None, lambda: [None], None, ours.reference)
        fit_times.append(time.perf_counter() - t)
    header = " | ".join(f"all pairs N={n} (s)" for n in args.n)
    # peak RSS is the process's high-water mark after the method ran (methods run in this order)
    print(f"\n| method | time per pair (s) | process peak RSS (GiB) | {header} |")
    print("|---|---|---|" + "---|" * len(args.n))
    for name, pp, rss, _, totals in rows:
        cells = [f"{totals[n][0]:.1f}{' est.' if totals[n][1] else ''}" if n in totals else "-" for n in args.n]
        print(f"| {name} | {pp:.3f} | {rss:.2f} | " + " | ".join(cells) + " |")
    median = median_high(pose_times)
    icp_median = median_high(p - s for p, s in zip(pose_times, surface_times, strict=True))
    print(f"\npose stage ({stage.mode}: surface of the mask + ICP) per vertebra: median {median:.3f} s, "
          f"max {max(pose_times):.3f} s over {len(pose_times)} vertebrae (median surface "
          f"{median_high(surface_times):.3f} s, ICP {icp_median:.3f} s)")
    print(f"fit onto the U-Net's mask ({ours.predicted_fit}) per vertebra: median "
          f"{median_high(fit_times):.3f} s, max {max(fit_times):.3f} s")
    if args.json:
        table = [{"method": name, "time_per_pair_s": pp, "peak_rss_GiB": rss,
                  **{f"all_pairs_N{n}_s": totals[n][0] for n in totals}} for name, pp, rss, _, totals in rows]
        args.json.write_text(json.dumps({"device": args.device, "rows": table, "pose_stage_median_s": median,
                                          "predicted_fit_median_s": median_high(fit_times)}))


if __name__ == "__main__":
    main()
