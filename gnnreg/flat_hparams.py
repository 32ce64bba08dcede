"""The flat hyperparameters of earlier gnnreg versions (one key per setting, e.g. ``lambda_edge``,
``pose_init``, ``interpolator_smoothing``) mapped onto the parts of
:class:`gnnreg.lightning_module.GNNRegModule`, so that a checkpoint written with them still loads."""

from __future__ import annotations

import inspect

__all__ = ["parts_from_flat"]

#: flat key -> the pose stage's argument (:class:`gnnreg.model.pose_stage.PoseStage`)
POSE = {"pose_init": "mode", "pose_target": "target", "pose_trim": "trim"}
#: flat key -> Phi's field (:class:`gnnreg.registration.phi.Phi`)
PHI = {"interpolator": "kind", "interpolator_smoothing": "smoothing",
       "interpolator_tangential_weight": "tangential_weight", "interpolator_centres": "centres",
       "interpolator_inverse_consistent": "inverse_consistent"}
OPTIMISATION = ("lr_cnn", "lr_gnn", "weight_decay")
MODULE = ("spacing_mm", "reference_landmarks", "variable_reference")


def _list(value):
    return list(value) if isinstance(value, tuple) else value


def parts_from_flat(flat: dict) -> dict:
    """The module's arguments (``network``, ``loss``, ``pose_stage``, ``phi``, ``optimisation`` as
    ``{class_path, init_args}`` mappings, and the module-level keys) from flat hyperparameters."""
    from gnnreg.losses import CompositeLoss
    from gnnreg.model import CNNGNN

    network_keys = set(inspect.signature(CNNGNN).parameters) - {"spacing_mm"}
    loss_keys = set(inspect.signature(CompositeLoss).parameters)
    parts = {"network": {}, "loss": {}, "pose_stage": {}, "phi": {}, "optimisation": {}}
    module, unknown = {}, []
    for key, value in flat.items():
        value = _list(value)
        if key in MODULE:
            module[key] = value
        elif key in POSE:
            parts["pose_stage"][POSE[key]] = value
        elif key in PHI:
            parts["phi"][PHI[key]] = value
        elif key in OPTIMISATION:
            parts["optimisation"][key] = value
        elif key in network_keys:
            parts["network"][key] = value
        elif key in loss_keys:
            parts["loss"][key] = value
        else:
            unknown.append(key)
    if unknown:
        raise ValueError(f"GNNRegModule: unknown hyperparameters {sorted(unknown)} (neither a part's setting "
                         "nor one of the flat keys of earlier versions)")
    return {**{name: {"init_args": args} for name, args in parts.items()}, **module}
