"""``gnnreg subregions``: propose, review and apply the nine sub-region cutting planes.

    gnnreg subregions propose --image CT.nii.gz --labels LAB.nii.gz --vertebra L3 --out DIR
        writes DIR/<case>_<vertebra>.planes.json (gnnreg-planes/1, :mod:`gnnreg.mesh.labels`) and
        DIR/<case>_<vertebra>.ply, the vertebra's surface with per-vertex sub-region labels and
        colours (:data:`gnnreg.mesh.io.SUBREGION_COLORS`) to review in MeshLab / 3D Slicer.
    gnnreg subregions export --planes P.json --labels LAB.nii.gz --vertebra L3 --out mesh.ply
        labels the vertebra's surface from a (reviewed, hand-edited) planes file.

Planes come from :func:`data_modules.subregion_planes.propose_planes`. Bad input ends with
``error: <file>: <problem>`` (exit status 2) when run through :func:`gnnreg.cli.main`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

DESCRIPTION = "propose the 9 sub-region cutting planes of a vertebra, or label a mesh from them"
LABEL_CONVENTIONS = ("verse", "totalseg", "xvertseg")


def label_names(convention: str) -> dict[int, str]:
    """``{label value: vertebra name}`` of a label-map convention."""
    if convention == "verse":
        from data_modules.records import VERSE_LABELS

        return dict(VERSE_LABELS)
    if convention == "totalseg":
        from data_modules.datasets.totalseg import TOTALSEG_V2_SPINE

        return dict(TOTALSEG_V2_SPINE)
    if convention == "xvertseg":
        from data_modules.datasets.xvertseg import XVERTSEG_LABELS

        return dict(XVERTSEG_LABELS)
    raise ValueError(f"unknown --label-names {convention!r}; known: {list(LABEL_CONVENTIONS)}")


def vertebra_mask(labels_path: Path, vertebra: str, convention: str) -> tuple[np.ndarray, np.ndarray]:
    """Binary mask and affine of ``vertebra`` in the label map ``labels_path``."""
    from data_modules.errors import DataError
    from data_modules.io import load_volume

    if not labels_path.is_file():
        raise DataError(labels_path, "label map not found")
    names = label_names(convention)
    values = [v for v, n in names.items() if n == vertebra]
    if not values:
        raise DataError(labels_path, f"vertebra {vertebra!r} has no label in the {convention} convention "
                                     f"(names: {', '.join(dict.fromkeys(names.values()))})")
    volume = load_volume(labels_path, labels=True)
    mask = volume.array == values[0]
    if not mask.any():
        present = sorted(int(v) for v in np.unique(volume.array) if v)
        raise DataError(labels_path, f"vertebra {vertebra} (label {values[0]}, {convention}) is absent; "
                                     f"the map holds labels {present}")
    return mask, volume.affine


def labelled_surface(mask: np.ndarray, affine: np.ndarray, planes: dict, name: str, out: Path) -> np.ndarray:
    """Write the surface of ``mask`` labelled by ``planes`` to the PLY ``out``; returns the labels."""
    from gnnreg.mesh.io import labels_to_colors, write_ply
    from gnnreg.mesh.labels import labels_from_planes
    from gnnreg.mesh.surface import mask_to_mesh

    mesh = mask_to_mesh(mask, affine, smoothing_iterations=10, name=name)
    labels = labels_from_planes(np.asarray(mesh.vertices), planes)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_ply(out, mesh.vertices, mesh.faces, labels=labels, colors=labels_to_colors(labels))
    return labels


def _summary(labels: np.ndarray) -> str:
    from gnnreg import SUBREGIONS

    counts = np.bincount(labels, minlength=len(SUBREGIONS) + 1)
    return " ".join(f"{name}={counts[i + 1]}" for i, name in enumerate(SUBREGIONS))


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--labels", required=True, type=Path, help="vertebra label map (NIfTI, MetaImage, NRRD)")
    p.add_argument("--vertebra", required=True, help="vertebra name, e.g. L3")
    p.add_argument("--label-names", default="verse", choices=LABEL_CONVENTIONS,
                   help="label value convention of the map (default: verse, 20..24 = L1..L5)")


def cmd_propose(args: argparse.Namespace) -> int:
    from data_modules.datasets.lumseg import volume_stem
    from data_modules.errors import DataError
    from data_modules.io import load_volume
    from data_modules.preprocess import check_pair
    from data_modules.subregion_planes import propose_planes
    from gnnreg.mesh.labels import write_planes

    if not args.image.is_file():
        raise DataError(args.image, "image not found")
    mask, affine = vertebra_mask(args.labels, args.vertebra, args.label_names)
    check_pair(load_volume(args.image), load_volume(args.labels, labels=True))
    case = args.case or volume_stem(args.image) or args.image.stem
    try:
        planes = propose_planes(mask, affine, name=f"{args.labels} [{args.vertebra}]")
    except ValueError as exc:
        raise DataError(args.labels, f"cannot propose planes for {args.vertebra}: {exc}") from None
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / f"{case}_{args.vertebra}"
    planes_path, ply_path = stem.with_name(stem.name + ".planes.json"), stem.with_name(stem.name + ".ply")
    write_planes(planes_path, planes)
    labels = labelled_surface(mask, affine, planes, f"{args.labels} [{args.vertebra}]", ply_path)
    print(f"wrote {planes_path} and {ply_path} ({len(labels)} vertices: {_summary(labels)})")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from data_modules.errors import DataError
    from gnnreg.mesh.labels import read_planes

    if not args.planes.is_file():
        raise DataError(args.planes, "planes file not found")
    try:
        planes = read_planes(args.planes)
    except UnicodeDecodeError:
        raise DataError(args.planes, "not a planes file (not UTF-8 text)") from None
    except ValueError as exc:  # read_planes' messages start with the file name already
        message = str(exc).removeprefix(f"{args.planes}: ")
        raise DataError(args.planes, message) from None
    mask, affine = vertebra_mask(args.labels, args.vertebra, args.label_names)
    labels = labelled_surface(mask, affine, planes, f"{args.labels} [{args.vertebra}]", args.out)
    print(f"wrote {args.out} ({len(labels)} vertices: {_summary(labels)})")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gnnreg subregions", description=DESCRIPTION)
    sub = p.add_subparsers(dest="action", required=True, metavar="{propose,export}")
    prop = sub.add_parser("propose", help="propose planes from a label map; write planes JSON + labelled PLY",
                          description="Propose the nine cutting planes of one vertebra automatically "
                                      "(data_modules.subregion_planes) and write them with a labelled mesh.")
    prop.add_argument("--image", required=True, type=Path, help="the CT the label map belongs to")
    _common(prop)
    prop.add_argument("--out", required=True, type=Path, help="output folder")
    prop.add_argument("--case", default=None, help="case name of the outputs (default: the image name)")
    prop.set_defaults(run=cmd_propose)
    exp = sub.add_parser("export", help="label a vertebra mesh from a (reviewed) planes file",
                         description="Label the surface of one vertebra from a gnnreg-planes/1 file.")
    exp.add_argument("--planes", required=True, type=Path, help="planes JSON (gnnreg-planes/1)")
    _common(exp)
    exp.add_argument("--out", required=True, type=Path, help="output PLY")
    exp.set_defaults(run=cmd_export)
    return p


def cmd_subregions(argv: list[str]) -> int:
    """Entry point of ``gnnreg subregions ...`` (the module docstring)."""
    args = parser().parse_args(argv)
    return args.run(args)
