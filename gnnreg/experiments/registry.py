"""The named experiments of the paper's Table 3 (ablations) and appendix TRE tables (baselines), and
the profiles they run under.

An experiment is a list of config overrides applied, in order, after the profile's complete config
(``configs/<profile>.yaml``) and the profile's experiment budget (``budgets/<profile>.yaml`` beside this
module, when it exists) and before the experiment's own budget in that profile
(``budgets/<profile>/<name>.yaml`` when it exists), exactly as ``gnnreg fit --config A
--config B ...`` merges them; its ``label`` is the
row name the paper prints. NiftyReg variants have no training: they are evaluated directly
(``gnnreg evaluate --niftyreg ssd|nmi``) and, being deterministic, run for one seed only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

#: The repository root (configs/ and sweeps/ live here).
ROOT = Path(__file__).resolve().parents[2]
#: The experiment budgets: ``<profile>.yaml`` and ``<profile>/<experiment>.yaml``.
BUDGETS = Path(__file__).resolve().parent / "budgets"

__all__ = ["ABLATIONS", "BASELINES", "BUDGETS", "EXPERIMENTS", "PROFILES", "ROOT", "Experiment", "Profile", "get",
           "get_profile"]


@dataclass(frozen=True)
class Experiment:
    """One row of a results table: ``name`` (file stem, sweep value), the paper's row ``label``,
    the override ``configs`` (paths relative to the repository root), ``group`` ("ablation" or
    "baseline"), ``niftyreg`` (the reg_f3d similarity of an evaluation-only NiftyReg row) and
    ``seeded`` (False: the result does not depend on the seed, so one seed is run)."""

    name: str
    label: str
    configs: tuple[str, ...] = ()
    group: str = "ablation"
    niftyreg: str | None = None
    seeded: bool = True

    @property
    def trains(self) -> bool:
        return self.niftyreg is None

    def config_paths(self) -> list[Path]:
        return [ROOT / c for c in self.configs]


def _ablation(name: str, label: str, paper_method: bool = True) -> Experiment:
    """A Table 3 row: the paper's method (``configs/ablations/paper_method.yaml``: no pose stage,
    whatever the profile's default) then the row's own override; ``paper_method=False`` for our
    rows that set the pose stage themselves."""
    base = ("configs/ablations/paper_method.yaml",) if paper_method else ()
    return Experiment(name, label, (*base, f"configs/ablations/{name}.yaml"))


def _baseline(name: str, label: str) -> Experiment:
    return Experiment(name, label, (f"configs/baselines/{name}.yaml",), group="baseline")


#: Table 3, in the paper's row order, then our extra rows "Ours + global", "Ours + pose init" and
#: "Ours + pose + part".
ABLATIONS: tuple[Experiment, ...] = (
    _ablation("ours", "Ours"),
    _ablation("variable_ref", "Variable ref."),
    _ablation("no_normal_features", "w/o norm. feat."),
    _ablation("constant_lambda_vox", "Constant λ_vox"),
    _ablation("classical_chamfer", "Classical chamfer"),
    _ablation("laplacian", "Laplacian"),
    _ablation("no_disp_reg", "w/o disp. reg."),
    _ablation("constant_lambda_edge", "Constant λ_edge"),
    _ablation("ours_global", "Ours + global"),
    _ablation("ours_pose", "Ours + pose init"),
    _ablation("ours_pose_part", "Ours + pose + part", paper_method=False),
)

#: The appendix TRE tables' baselines, in the paper's row order (after "Ours").
BASELINES: tuple[Experiment, ...] = (
    _baseline("weaklysup_bce", "WeaklySup-BCE"),
    _baseline("weaklysup_dice", "WeaklySup-Dice"),
    _baseline("weaklysup_bce_ssd", "WeaklySup-BCE-SSD"),
    _baseline("voxelmorph_bce_ssd", "VoxelMorph-BCE-SSD"),
    _baseline("voxelmorph_dice", "VoxelMorph-Dice"),
    _baseline("voxelmorph_dice_ssd", "VoxelMorph-Dice-SSD"),
    _baseline("voxelmorph_dice_ncc", "VoxelMorph-Dice-NCC"),
    Experiment("niftyreg_ssd", "NiftyReg-SSD", group="baseline", niftyreg="ssd", seeded=False),
    Experiment("niftyreg_nmi", "NiftyReg-NMI", group="baseline", niftyreg="nmi", seeded=False),
)

EXPERIMENTS: dict[str, Experiment] = {e.name: e for e in ABLATIONS + BASELINES}


def get(name: str) -> Experiment:
    """The experiment called ``name``; a clear error lists the known names."""
    try:
        return EXPERIMENTS[name]
    except KeyError:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}") from None


@dataclass(frozen=True)
class Profile:
    """A compute profile: its complete config, the optional experiment budget override, the phantom
    data set generated when the data root is missing (``(cases, spacing_mm)`` at seed 0, or None:
    the profile expects real data), the default data root, the number of random test pairs for
    TRE-pair and how many seeds the learning baselines get."""

    name: str
    phantoms: tuple[int, float] | None
    n_pairs: int = 100
    data_root: str = "data/phantoms"
    #: how many of the given seeds the learning baselines run (None: all); the ablations run all
    baseline_seeds: int | None = None

    @property
    def config(self) -> Path:
        return ROOT / "configs" / f"{self.name}.yaml"

    @property
    def budget(self) -> Path | None:
        path = BUDGETS / f"{self.name}.yaml"
        return path if path.is_file() else None

    def base_configs(self) -> list[Path]:
        return [self.config] + ([self.budget] if self.budget else [])

    def experiment_budget(self, name: str) -> Path | None:
        """``budgets/<profile>/<name>.yaml``: one experiment's own budget in this profile
        (a learning baseline's steps, chosen by its validation curve), merged after its overrides."""
        path = BUDGETS / self.name / f"{name}.yaml"
        return path if path.is_file() else None

    def run_configs(self, exp: Experiment) -> list[Path]:
        """The configs of one run of ``exp``, in merge order."""
        budget = self.experiment_budget(exp.name)
        return [*self.base_configs(), *exp.config_paths(), *([budget] if budget else [])]


PROFILES: dict[str, Profile] = {
    "smoke": Profile("smoke", phantoms=(6, 2.0), n_pairs=4, data_root="data/phantoms-smoke"),
    # the cpu profile's data: as `make demo` writes them (24 cases at 1 mm, seed 0); the learning
    # baselines get one seed so that `make ablation-all` fits the 2-core time budget
    "cpu": Profile("cpu", phantoms=(24, 1.0), n_pairs=100, baseline_seeds=1),
    "paper": Profile("paper", phantoms=None, n_pairs=100),
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}") from None
