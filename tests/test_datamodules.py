"""Per-dataset and mixed DataModules built from YAML (class_path configs, as ``gnnreg prepare``
does), on tiny datasets written in each dataset's own layout; the paper profile's keys."""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk
import yaml

from data_modules.config import build_datamodule
from data_modules.dataset_datamodules import MixedSpineDataModule, check_sources
from data_modules.datasets.spiseg import SPISEG_LABELS
from data_modules.datasets.totalseg import class_file_name
from data_modules.datasets.xvertseg import XVERTSEG_LABELS
from data_modules.records import VERSE_LABELS

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SHAPE = (14, 14, 26)
AFFINE = np.array([[2.0, 0, 0, -14], [0, 2.0, 0, 3], [0, 0, 2.0, -20], [0, 0, 0, 1]])
VERTEBRAE = ("L2", "L3")
#: small, fast preprocessing: 2 mm, 8x8x6 crops around 10x10x8 mm boxes
PREP = {"spacing": 2.0, "crop_size": [8, 8, 6], "margin": 1, "mesh_smoothing": 2,
        "reference_vertices": 40, "reference_smoothing": 2, "vertebrae": list(VERTEBRAE)}


def value_of(names: dict[int, str], vertebra: str) -> int:
    return next(v for v, n in names.items() if n == vertebra)


def spine(values: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """CT (HU) and label map with one 5x5x4-voxel box per value, first value on top."""
    labels = np.zeros(SHAPE, np.uint8)
    for n, value in enumerate(values):
        top = SHAPE[2] - 6 - 7 * n
        labels[4:9, 4:9, top - 4:top] = value
    image = np.where(labels > 0, 700, 40).astype(np.int16)
    return image, labels


def save(array: np.ndarray, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".mhd":  # MetaImage through SimpleITK: LPS, identity direction
        img = sitk.GetImageFromArray(np.ascontiguousarray(array.transpose(2, 1, 0)))
        img.SetSpacing((2.0, 2.0, 2.0))
        sitk.WriteImage(img, str(path))
    else:
        nib.save(nib.Nifti1Image(array, AFFINE), str(path))


def write_dataset(kind: str, root: Path, cases: int) -> None:
    """``cases`` cases of ``kind`` in that dataset's layout (VerSe: two scans per subject)."""
    for i in range(1, cases + 1):
        if kind == "xvertseg":
            image, labels = spine([value_of(XVERTSEG_LABELS, v) for v in VERTEBRAE])
            save(image + 1000, root / "xVertSeg.v1" / "Data1" / "images" / f"image{i:03d}.mhd")
            save(labels, root / "xVertSeg.v1" / "Data1" / "masks" / f"mask{i:03d}.mhd")
        elif kind == "spiseg":
            image, labels = spine([value_of(SPISEG_LABELS, v) for v in VERTEBRAE])
            save(image, root / "train" / f"case{i}.nii.gz")
            save(labels, root / "train" / f"case{i}_label.nii.gz")
        elif kind == "lumseg":
            image, labels = spine([int(v[1]) for v in VERTEBRAE])  # LumSeg's 1..5 = L1..L5
            save(image, root / "images" / f"case{i}.nii.gz")
            save(labels, root / "labels" / f"case{i}.nii.gz")
        elif kind == "verse":
            image, labels = spine([value_of(VERSE_LABELS, v) for v in VERTEBRAE])
            sub = f"sub-verse{i:03d}"
            for scan in ("dir-ax", "dir-sag"):
                save(image, root / "rawdata" / sub / f"{sub}_{scan}_ct.nii.gz")
                save(labels, root / "derivatives" / sub / f"{sub}_{scan}_seg-vert_msk.nii.gz")
        elif kind == "totalseg":
            image, _ = spine([1, 2])
            save(image, root / f"s{i:04d}" / "ct.nii.gz")
            for n, v in enumerate(VERTEBRAE):
                save(spine([0] * n + [1])[1], root / f"s{i:04d}" / "segmentations" / f"{class_file_name(v)}.nii.gz")


def build(tmp_path: Path, data: dict):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump({"data": data}))
    dm = build_datamodule(["--config", str(cfg)], "gnnreg prepare", "test")
    dm.prepare_data(progress=False)
    dm.setup()
    return dm


MODULES = {
    "xvertseg": ("XVertSegDataModule", {"hu_offset": -1000.0}, 2, 2),
    "spiseg": ("SpiSegDataModule", {}, 2, 2),
    "lumseg": ("LumSegDataModule", {"image_glob": "images/*.nii.gz", "label_pattern": "../labels/{case}",
                                    "label_names": {1: "L1", 2: "L2", 3: "L3", 4: "L4", 5: "L5"}}, 2, 2),
    "verse": ("VerSeDataModule", {}, 2, 4),
    "totalseg": ("TotalSegmentatorDataModule", {"merge_dir": "MERGE"}, 2, 2),
}


@pytest.mark.parametrize("kind", list(MODULES))
def test_dataset_module_from_yaml(tmp_path, kind):
    cls, options, subjects, cases = MODULES[kind]
    root = tmp_path / kind
    write_dataset(kind, root, subjects)
    options = {k: (str(tmp_path / "merged") if v == "MERGE" else v) for k, v in options.items()}
    dm = build(tmp_path, {"class_path": f"data_modules.dataset_datamodules.{cls}",
                          "init_args": {"root": str(root), "cache_dir": str(tmp_path / "cache"),
                                        "split": {"train": 1, "test": 1}, **options, **PREP}})
    assert type(dm).__name__ == cls and dm.dataset == kind
    assert {k: v for k, v in options.items() if k in dm.dataset_options} == {
        k: v for k, v in dm.dataset_options.items() if k in options}  # typed options reach the reader
    prepared = dm.prepare_data()
    assert len(prepared) == cases and sum(len(p) for p in prepared.values()) == cases * len(VERTEBRAE)
    train, test = dm.splits["train"], dm.splits["test"]
    assert len(train) == len(test) == 1 and not set(train) & set(test)  # subjects, not scans, are split
    assert len(dm.samples["train"]) == len(dm.samples["test"]) == cases // subjects * len(VERTEBRAE)
    assert dm.reference_path is not None and dm.reference_path.is_file()
    assert dm.reference_mesh.case in {Path(p).name.split("__")[0] for p in dm.samples["train"]}


def test_mixed_sources_are_prefixed_and_split_by_subject(tmp_path):
    sources = []
    for kind, n in (("xvertseg", 2), ("spiseg", 3), ("lumseg", 2)):
        write_dataset(kind, tmp_path / kind, n)
        opts = {"hu_offset": -1000.0} if kind == "xvertseg" else {}
        if kind == "lumseg":
            opts = {"image_glob": "images/*.nii.gz", "label_pattern": "../labels/{case}",
                    "label_names": {2: "L2", 3: "L3"}}
        sources.append({"dataset": kind, "root": str(tmp_path / kind), "options": opts})
    dm = build(tmp_path, {"class_path": "data_modules.dataset_datamodules.MixedSpineDataModule",
                          "init_args": {"sources": sources, "cache_dir": str(tmp_path / "cache"),
                                        "split": {"train": 4, "test": 3}, "seed": 1, **PREP}})
    assert isinstance(dm, MixedSpineDataModule)
    records = {r.case: r for r in dm.records()}
    # spiseg and lumseg both have a "case1": prefixes keep them apart
    assert {"spiseg-case1", "lumseg-case1", "xvertseg-image001"} <= set(records)
    assert len(records) == 7 and all(r.subject.startswith(r.case.split("-")[0] + "-") for r in records.values())
    assert sum(len(p) for p in dm.prepare_data().values()) == 7 * len(VERTEBRAE)
    train, test = set(dm.splits["train"]), set(dm.splits["test"])
    assert len(train) == 4 and len(test) == 3 and not train & test  # the paper's counts, normalised
    assert train | test == {r.subject for r in records.values()}
    for split, subjects in (("train", train), ("test", test)):
        cases = {Path(p).name.split("__")[0] for p in dm.samples[split]}
        assert {records[c].subject for c in cases} <= subjects
    assert dm.reference_path.is_file()


def test_mixed_source_validation():
    good = {"dataset": "verse", "root": "/x"}
    assert check_sources([good])[0]["name"] == "verse"
    with pytest.raises(ValueError, match="duplicate source name 'verse'"):
        check_sources([good, good])
    with pytest.raises(ValueError, match=r"name 'my_set' must be letters and digits"):
        check_sources([{**good, "name": "my_set"}])
    with pytest.raises(ValueError, match="unknown dataset 'versee'"):
        check_sources([{"dataset": "versee", "root": "/x"}])
    with pytest.raises(ValueError, match=r"sources\[0\] needs 'dataset' and 'root'"):
        check_sources([{"dataset": "verse"}])
    with pytest.raises(ValueError, match="non-empty list"):
        check_sources([])


def _keys(node) -> set[str]:
    if not isinstance(node, dict):
        return set()
    return {k for k in node} | {f"{k}.{sub}" for k, v in node.items() for sub in _keys(v)}


def test_profiles_are_the_base_plus_deltas_and_paper_has_the_papers_values():
    from gnnreg.config_files import config_chain, merged_config

    assert config_chain(CONFIGS / "smoke.yaml") == [CONFIGS / "base.yaml", CONFIGS / "cpu.yaml", CONFIGS / "smoke.yaml"]
    base = yaml.safe_load((CONFIGS / "base.yaml").read_text())
    for name in ("cpu", "smoke", "paper"):  # a delta: the base's sections, fewer keys than the base
        delta = yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())
        assert set(delta) - {"base"} <= set(base) and len(_keys(delta)) < len(_keys(base)), name
    paper = merged_config(CONFIGS / "paper.yaml")
    model, data = paper["model"]["init_args"], paper["data"]["init_args"]
    net, loss = model["network"]["init_args"], model["loss"]["init_args"]
    assert data["spacing"] == 0.5 and data["crop_size"] == [192, 192, 128] and data["margin"] == 8
    assert net["encoder_channels"] == [16, 32, 64, 128, 256] and net["steps"] == 4
    assert (net["gnn_hidden"], net["gnn_layers_per_step"]) == (64, 3)
    assert net["alphas"] == [-2.0, -1.0, 0.0, 1.0, 2.0]
    assert loss["delay_schedule"] == {"kind": "delay", "center": 3000, "scale": 1}
    assert loss["seg_schedule"] == loss["edge_schedule"] == {"kind": "decay", "center": 10000, "scale": 1000}
    opt = model["optimisation"]["init_args"]
    assert (opt["lr_cnn"], opt["lr_gnn"]) == (1e-4, 5e-5)
    assert model["pose_stage"]["init_args"]["mode"] == "none"
    assert model["phi"]["init_args"]["kind"] == "piecewise_linear"


@pytest.mark.parametrize("name", ["paper_mixed", "verse", "totalsegmentator"])
def test_data_configs_instantiate(tmp_path, name):
    cfg = CONFIGS / "data" / f"{name}.yaml"
    dm = build_datamodule(["--config", str(cfg), "--data.init_args.cache_dir", str(tmp_path)], "t", "t")
    assert dm.preprocess.spacing == 0.5 and dm.preprocess.crop_size == (192, 192, 128)
    if name == "paper_mixed":
        assert [s["name"] for s in dm.sources] == ["xvertseg", "spiseg", "lumseg"]
        assert dm.vertebrae == ["L1", "L2", "L3", "L4", "L5"] and dm.split == {"train": 24, "test": 11}
