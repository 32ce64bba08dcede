"""The LightningModule shared by the learning-based baselines (VoxelMorph, WeaklySup).

Training follows the paper's protocol (Sec. 3): "trained in a weakly-supervised algorithm, with
the same supervising labels, training set, and reference case" as ours. The moving image is the
reference vertebra's centred crop (``datamodule.reference_item()``, the image the reference mesh
came from) and the fixed image is each training crop; the network predicts a displacement on the
fixed grid (:mod:`gnnreg.baselines.dense`) and the loss is

    L = lambda_label * L_label(warp(mask_ref), mask_fixed)
      + lambda_image * L_image(warp(image_ref), image_fixed)
      + lambda_smooth * R(u)

with ``label_loss`` in {bce, dice, none} (multi-scale over ``label_scales``), ``image_loss`` in
{ssd, ncc, none} and ``smoothness`` in {gradient, bending} (:mod:`gnnreg.baselines.losses`), so
each variant of the paper's appendix tables is a config value.

The reference crop and the reference mesh's world vertices, sub-region labels and target points
travel inside the checkpoint, so :func:`load_dense_module` rebuilds a method from a checkpoint alone.
Validation logs ``val/tre_reference`` (reference targets carried to the target vs the target's
true targets, mean over sub-regions, mm) and ``val/dice`` (warped reference mask vs target mask),
the keys "Ours" logs, and the same two for centre alignment (``val/dice_centre``,
``val/tre_reference_centre``) as the floor of the convergence figure.
"""

from __future__ import annotations

import importlib
from functools import partial
from pathlib import Path

import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gnnreg.baselines import losses
from gnnreg.baselines.dense import DenseField, item_crop_to_world, warp
from gnnreg.baselines.reference_image import ReferenceImage
from gnnreg.evaluation.metrics import dice

__all__ = ["DenseRegistrationModule", "load_dense_module", "mean_target_error"]


def mean_target_error(moved: np.ndarray, names: list[str], truth_names: list[str], truth: np.ndarray) -> float:
    """Mean Euclidean distance (mm) between carried reference targets and the true targets of the
    sub-regions both sides have (the paper's TRE-reference, averaged over sub-regions)."""
    errors = [np.linalg.norm(moved[names.index(n)] - truth[i]) for i, n in enumerate(truth_names) if n in names]
    return float(np.mean(errors)) if errors else float("nan")


class DenseRegistrationModule(L.LightningModule):
    """Base class: subclasses build ``self.network`` (2 channels in, 3 out, on a grid whose sides
    are multiples of :attr:`size_multiple`) and may override :meth:`to_displacement`; they take
    their network arguments, the loss defaults that differ, and pass ``**kwargs`` on (LightningCLI
    resolves them to these parameters).

    Loss arguments: ``label_loss`` (bce | dice | none), ``image_loss`` (ssd | ncc | none),
    ``smoothness`` (gradient | bending), their weights ``lambda_label``, ``lambda_image``,
    ``lambda_smooth``, ``label_scales`` (Gaussian sigmas, voxels, of the multi-scale label loss),
    ``ncc_window``; optimiser: Adam with ``lr``, ``weight_decay``. ``spacing_mm`` is linked from
    the data config. ``normalize_intensity`` (default on) rescales each image to [0, 1] by its own
    minimum and maximum before the network and the image term see it, VoxelMorph's preprocessing:
    the crops' CT intensities span only ~0.3 of the unit range, and unscaled they left a Dice-trained
    VoxelMorph at Dice 0.68 after 200 cpu steps where scaled ones reached 0.84. The per-image
    minimum depends on what else a crop holds (on the phantoms 0.0 where air or the scanner's
    padding is in the crop, 0.25 where only fat is), so the same tissue maps to different values in
    the reference and the target and the SSD term compares them wrongly (on one training pair, SSD
    0.175 at the identity with min/max scaling, 0.014 with the window [0.25, 0.75], which doubles
    the contrast). ``intensity_window = [low, high]`` (in the
    prepared crop's units: the HU window [-1000, 2000] mapped to [0, 1]) replaces it by one fixed
    window for every image, ``(x - low) / (high - low)`` clamped to [0, 1], the CT analogue of
    VoxelMorph's [0, 1] scaling.

    ``smooth_before_warp`` (default off: the multi-scale label term smooths both labels after the
    warp, as DeepReg does) Gaussian-smooths the moving mask at each of ``label_scales`` *before* it
    is warped, and the fixed mask at the same scale. Why: a warped binary mask is exactly 0 or
    1 at the identity, where the clamped BCE has zero derivative, so BCE at scale 0 gives the field
    no gradient at all where training starts, and only the few fractional boundary voxels (weight
    1/p up to 1e6) later; smoothing after the warp leaves scale 0 as it is and gives the field a
    gradient only on the warped mask's one-voxel boundary. Smoothed before the warp, the mask is
    fractional over a band of ~3 sigma, where the field gets a gradient of the right sign. This is
    our departure from the references (VoxelMorph has no BCE term; DeepReg smooths after the warp).

    ``pre_align`` (``none``, the default, or ``affine``) puts NiftyReg's ``reg_aladin`` affine
    (:mod:`gnnreg.baselines.prealign`, flags ``pre_align_args``) before the network, as VoxelMorph's
    and Hu et al.'s pipelines put an affine step before theirs: the moving crop is resampled through
    it, the network predicts the residual displacement, and the composed map carries images and
    points (:class:`DenseField` with ``affine``). Image-only at training and inference alike; one
    ``reg_aladin`` run per training sample (its world affine serves every shifted crop of it, kept
    in memory for the run) and one per registered pair.

    Inputs are padded (replicating the border, on the high side of each axis so voxel indices are
    unchanged) to the next multiple of :attr:`size_multiple` and the field is cropped back: the
    cpu crop 48x48x32 thus fits a U-Net of any depth, the paper's 192x192x128 needs no padding up
    to five poolings.
    """

    size_multiple: int = 1

    def __init__(
        self,
        spacing_mm: float = 0.5,
        label_loss: str = "bce",
        image_loss: str = "none",
        smoothness: str = "gradient",
        lambda_label: float = 1.0,
        lambda_image: float = 1.0,
        lambda_smooth: float = 0.01,
        label_scales: list[float] = (0.0,),
        ncc_window: int = 9,
        normalize_intensity: bool = True,
        intensity_window: list[float] | None = None,
        smooth_before_warp: bool = False,
        pre_align: str = "none",
        pre_align_args: list[str] = (),
        lr: float = 1e-4,
        weight_decay: float = 0.0,
    ):
        super().__init__()
        # collects the subclass's constructor arguments too (Lightning walks the __init__ frames)
        self.save_hyperparameters()
        for arg, value, choices in (("label_loss", label_loss, losses.LABEL_LOSSES),
                                    ("image_loss", image_loss, losses.IMAGE_LOSSES),
                                    ("smoothness", smoothness, losses.SMOOTHNESS)):
            if value not in choices and not (arg != "smoothness" and value == "none"):
                options = sorted(choices) + ([] if arg == "smoothness" else ["none"])
                raise ValueError(f"{type(self).__name__}: {arg}={value!r}; choose one of {options}")
        if label_loss == "none" and image_loss == "none":
            raise ValueError(f"{type(self).__name__}: label_loss and image_loss are both 'none'")
        if intensity_window is not None and (len(intensity_window) != 2
                                             or not float(intensity_window[0]) < float(intensity_window[1])):
            raise ValueError(f"{type(self).__name__}: intensity_window must be [low, high] with low < high, "
                             f"got {intensity_window}")
        if pre_align not in ("none", "affine"):
            raise ValueError(f"{type(self).__name__}: pre_align={pre_align!r}; choose 'none' or 'affine'")
        if ncc_window < 1 or ncc_window % 2 == 0:
            raise ValueError(f"{type(self).__name__}: ncc_window must be a positive odd integer, got {ncc_window}")
        self.reference: ReferenceImage | None = None
        #: reg_aladin's world affines (target mm -> reference mm) of the reference onto each sample
        self._pre_affines: dict[tuple[str, str], np.ndarray] = {}
        self.pre_align_cache = None  # an AffineCache, next to the prepared data once set_data ran
        self._label = (None if label_loss == "none"
                       else losses.multiscale(losses.LABEL_LOSSES[label_loss], list(label_scales)))
        self._image = {"none": None, "ssd": losses.ssd_loss,
                       "ncc": partial(losses.ncc_loss, window=ncc_window)}[image_loss]
        self._smooth = losses.SMOOTHNESS[smoothness]

    network: nn.Module
    #: the method's row label in the paper's tables
    method_name: str = "Dense"

    @property
    def variant_name(self) -> str:
        """The appendix tables' label of this loss variant, e.g. ``VoxelMorph-BCE-SSD``."""
        labels = {"bce": "BCE", "dice": "Dice", "ssd": "SSD", "ncc": "NCC"}
        parts = [labels[v] for v in (self.hparams.label_loss, self.hparams.image_loss) if v != "none"]
        return "-".join([self.method_name, *parts])

    # ----------------------------------------------------------------- reference image
    def setup(self, stage: str) -> None:
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is None or getattr(dm, "reference_mesh", None) is None:
            if self.reference is None:
                raise RuntimeError(f"{type(self).__name__} needs a DataModule with a reference "
                                   "(reference_item / reference_mesh) or a checkpoint")
            return
        self.set_data(dm)

    def set_data(self, dm) -> None:
        """Take the reference crop and mesh from a set-up DataModule (a checkpoint's reference wins)."""
        spacing = float(dm.preprocess.spacing)
        if abs(spacing - self.hparams.spacing_mm) > 1e-9:
            raise ValueError(f"model spacing_mm={self.hparams.spacing_mm} differs from the data's spacing "
                             f"{spacing}: a checkpoint from an incompatible config")
        if self.reference is None:
            self.reference = ReferenceImage.from_datamodule(dm)
        self._use_cache_of(dm)
        if self.hparams.get("pre_align", "none") != "none":
            # one reg_aladin run per training sample, on its centred crop, before the first step
            for item in dm.dataset_for("train", train=False):
                self.pre_alignment(self.reference.item(), item)

    def _use_cache_of(self, dm) -> None:
        """Keep pre-alignments next to the DataModule's prepared data (shared by every baseline)."""
        from gnnreg.baselines.prealign import AffineCache

        root = getattr(getattr(dm, "cache", None), "root", None)
        if self.hparams.get("pre_align", "none") != "none" and root is not None:
            folder = Path(root) / "prealign"
            if self.pre_align_cache is None or self.pre_align_cache.folder != folder:
                self.pre_align_cache = AffineCache(folder)

    def registration_method(self, datamodule=None, name: str | None = None):
        """This model as an evaluation method (its reference comes from the checkpoint; a
        DataModule only lends its cache folder to the pre-alignment)."""
        from gnnreg.baselines.methods import DenseFieldMethod

        if datamodule is not None:
            self._use_cache_of(datamodule)
        return DenseFieldMethod(self, name=name)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["reference_image"] = None if self.reference is None else self.reference.state()
        checkpoint["module_class"] = f"{type(self).__module__}.{type(self).__qualname__}"

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        state = checkpoint.get("reference_image")
        if state is not None:
            self.reference = ReferenceImage(**state)

    # ----------------------------------------------------------------- network
    def to_displacement(self, output: torch.Tensor) -> torch.Tensor:
        """Network output -> displacement (voxels); identity unless a subclass integrates."""
        return output

    def forward(self, moving: torch.Tensor, fixed: torch.Tensor) -> torch.Tensor:
        """Displacement (B, 3, X, Y, Z) on the fixed grid for images (B, 1, X, Y, Z)."""
        self._check_pair(moving, fixed)
        return self._displacement(self.intensity(moving), self.intensity(fixed))

    def _check_pair(self, moving: torch.Tensor, fixed: torch.Tensor) -> None:
        if moving.shape != fixed.shape or moving.ndim != 5:
            raise ValueError(f"{type(self).__name__}: moving {tuple(moving.shape)} and fixed "
                             f"{tuple(fixed.shape)} must be (B, 1, X, Y, Z) of one shape")

    def _displacement(self, moving: torch.Tensor, fixed: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` on a checked pair already passed through :meth:`intensity`."""
        x = torch.cat([moving, fixed], dim=1)
        shape = x.shape[2:]
        m = self.size_multiple
        pad = [(-n) % m for n in shape]
        if any(pad):
            x = F.pad(x, (0, pad[2], 0, pad[1], 0, pad[0]), mode="replicate")
        u = self.to_displacement(self.network(x))
        return u[:, :, : shape[0], : shape[1], : shape[2]]

    def intensity(self, image: torch.Tensor) -> torch.Tensor:
        """Each (B, 1, X, Y, Z) image rescaled to [0, 1]: by ``intensity_window`` when set, else by
        its own min and max (a flat image to 0), or unchanged when ``normalize_intensity`` is off."""
        window = self.hparams.get("intensity_window")
        if window is not None:
            lo, hi = (float(v) for v in window)
            return ((image - lo) / (hi - lo)).clamp(0.0, 1.0)
        if not self.hparams.normalize_intensity:
            return image
        lo = image.amin(dim=(2, 3, 4), keepdim=True)
        span = image.amax(dim=(2, 3, 4), keepdim=True) - lo
        return (image - lo) / torch.where(span > 0, span, torch.ones_like(span))

    def loss_terms(self, moving_image, moving_mask, fixed_image, fixed_mask,
                   affine: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
        """The loss of one batch; ``affine`` (B, 4, 4): the pre-alignment's fixed voxel -> moving
        voxel maps (the network then sees the moving image resampled through them, and every warp
        composes them with its displacement in one resampling)."""
        self._check_pair(moving_image, fixed_image)
        # rescaled once: the network and the image term see the same [0, 1] images
        moving_image, fixed_image = self.intensity(moving_image), self.intensity(fixed_image)
        seen = moving_image if affine is None else warp(moving_image, torch.zeros_like(fixed_image).expand(
            -1, 3, -1, -1, -1), affine=affine)
        u = self._displacement(seen, fixed_image)
        hp = self.hparams
        terms = {"smooth": self._smooth(u)}
        total = hp.lambda_smooth * terms["smooth"]
        if self._label is not None:
            terms["label"] = self._label_term(moving_mask, u, fixed_mask, affine)
            total = total + hp.lambda_label * terms["label"]
        if self._image is not None:
            terms["image"] = self._image(warp(moving_image, u, affine=affine), fixed_image)
            total = total + hp.lambda_image * terms["image"]
        return total, terms

    def _label_term(self, moving_mask: torch.Tensor, u: torch.Tensor, fixed_mask: torch.Tensor,
                    affine: torch.Tensor | None = None) -> torch.Tensor:
        """The label loss of the warped moving mask against the fixed one, multi-scale over
        ``label_scales``: both smoothed after the warp, or with ``smooth_before_warp`` the moving mask
        smoothed before it (see the class docstring)."""
        if not self.hparams.get("smooth_before_warp"):
            return self._label(warp(moving_mask, u, affine=affine), fixed_mask)
        base = losses.LABEL_LOSSES[self.hparams.label_loss]
        return torch.stack([base(warp(losses.gaussian_smooth(moving_mask, s), u, affine=affine),
                                 losses.gaussian_smooth(fixed_mask, s))
                            for s in self.hparams.label_scales]).mean()

    def _reference_batch(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        if self.reference is None:
            raise RuntimeError(f"{type(self).__name__} has no reference image (set up with a DataModule)")
        image = self.reference.image.to(self.device)[None].expand(n, -1, -1, -1, -1)
        mask = self.reference.mask.to(self.device)[None].expand(n, -1, -1, -1, -1)
        return image, mask

    def _batch_items(self, batch: dict) -> list[dict]:
        """The batch's samples as crop dicts (``case`` / ``vertebra`` kept when the batch has them)."""
        items = []
        for b in range(batch["image"].shape[0]):
            item = {"image": batch["image"][b], "mask": batch["mask"][b], "model_to_world": batch["model_to_world"][b]}
            for key in ("case", "vertebra"):
                if key in batch:
                    item[key] = batch[key][b]
            if "targets" in batch:
                item["targets"], item["target_names"] = batch["targets"][b], batch["target_names"][b]
            items.append(item)
        return items

    def pre_alignment(self, moving: dict, fixed: dict) -> np.ndarray | None:
        """``pre_align: affine``: the world map fixed mm -> moving mm by ``reg_aladin``
        (:func:`gnnreg.baselines.prealign.aladin_affine`); None without pre-alignment. Kept in memory
        per sample when ``moving`` is the reference and ``fixed`` names its ``case`` and
        ``vertebra`` (a world affine holds for every crop of that sample)."""
        if self.hparams.get("pre_align", "none") == "none":
            return None
        from gnnreg.baselines.prealign import AffineCache

        key = None
        if moving.get("reference") and "case" in fixed and "vertebra" in fixed:
            key = (str(fixed["case"]), str(fixed["vertebra"]))
            if key in self._pre_affines:
                return self._pre_affines[key]
        if self.pre_align_cache is None:
            self.pre_align_cache = AffineCache()
        affine = self.pre_align_cache.get(fixed, moving, args=list(self.hparams.get("pre_align_args") or ()),
                                          threads=torch.get_num_threads())
        if key is not None:
            self._pre_affines[key] = affine
        return affine

    def _voxel_maps(self, items: list[dict], moving: dict) -> torch.Tensor | None:
        """(B, 4, 4) fixed voxel -> moving voxel maps of the pre-alignment, or None without it."""
        from gnnreg.baselines.prealign import voxel_map

        maps = []
        for item in items:
            affine = self.pre_alignment(moving, item)
            if affine is None:
                return None
            maps.append(voxel_map(affine, item_crop_to_world(item), item_crop_to_world(moving)))
        return torch.as_tensor(np.stack(maps), dtype=torch.float32, device=self.device)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        n = batch["image"].shape[0]
        image, mask = self._reference_batch(n)
        affine = self._voxel_maps(self._batch_items(batch), self.reference.item())
        total, terms = self.loss_terms(image, mask, batch["image"], batch["mask"], affine)
        self.log("train/loss", total, prog_bar=True, batch_size=n)
        for name, value in terms.items():
            self.log(f"train/{name}", value, batch_size=n)
        return total

    # ----------------------------------------------------------------- registration
    @torch.no_grad()
    def register(self, moving: dict, fixed: dict) -> DenseField:
        """Register two crop dicts (``image`` (1, X, Y, Z) and ``model_to_world`` or
        ``crop_to_world``): the field on ``fixed``'s grid, mapping it into ``moving`` (through the
        pre-alignment when there is one)."""
        m = moving["image"].float().to(self.device)[None]
        f = fixed["image"].float().to(self.device)[None]
        fixed_to_world, moving_to_world = item_crop_to_world(fixed), item_crop_to_world(moving)
        affine = self.pre_alignment(moving, fixed)
        vox = None
        if affine is not None:
            from gnnreg.baselines.prealign import voxel_map

            vox = voxel_map(affine, fixed_to_world, moving_to_world)
            m = warp(m, torch.zeros(1, 3, *f.shape[2:], device=self.device),
                     affine=torch.as_tensor(vox, dtype=torch.float32, device=self.device)[None])
        u = self(m, f)[0]
        return DenseField(u, fixed_to_world, moving_to_world, vox)

    def evaluate_item(self, item: dict, centre: bool = False) -> dict:
        """Dice of the warped reference mask and the mean TRE-reference for one target crop; with
        ``centre``, those of the zero field instead (centre alignment: both crops are cut around their
        vertebra, so no displacement matches the centres)."""
        ref = self.reference
        if centre:
            fld = DenseField(torch.zeros(3, *ref.image.shape[1:]), item_crop_to_world(item), ref.crop_to_world)
        else:
            fld = self.register(ref.item(), item)
        warped = fld.warp(ref.mask, mode="bilinear")[0].numpy() > 0.5
        row = {"dice": dice(warped, item["mask"][0].cpu().numpy() > 0.5)}
        if ref.targets_world is not None and "targets" in item:
            moved = fld.moving_to_fixed(ref.targets_world).points
            row["tre_reference"] = mean_target_error(moved, ref.target_names, list(item["target_names"]),
                                                     np.asarray(item["targets"], np.float64))
        return row

    def _eval_step(self, batch: dict, prefix: str) -> None:
        for item in self._batch_items(batch):
            for key, value in self.evaluate_item(item).items():
                self.log(f"{prefix}/{key}", float(value), batch_size=1, prog_bar=True)
            if prefix == "val":  # the floor the convergence figure draws (gnnreg experiment aggregate)
                for key, value in self.evaluate_item(item, centre=True).items():
                    self.log(f"val/{key}_centre", float(value), batch_size=1)

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        fields = [self.register(self.reference.item(), item) for item in self._batch_items(batch)]
        return {"case": batch["case"], "vertebra": batch["vertebra"],
                "displacement": torch.stack([f.displacement for f in fields]).float(),
                "affine": torch.stack([torch.from_numpy(f.affine) for f in fields])}

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)


def load_dense_module(path, map_location="cpu") -> DenseRegistrationModule:
    """Rebuild a trained baseline from its checkpoint alone (its class is recorded in it)."""
    checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    qualname = checkpoint.get("module_class")
    if not qualname:
        raise ValueError(f"{path}: not a gnnreg baseline checkpoint (no 'module_class' entry)")
    module_name, _, cls_name = qualname.rpartition(".")
    cls = getattr(importlib.import_module(module_name), cls_name)
    return cls.load_from_checkpoint(path, map_location=map_location).eval()
