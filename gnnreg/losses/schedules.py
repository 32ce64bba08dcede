"""Loss-weight schedules of Section 3 (arctan ramps in the training step t)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

ScheduleKind = Literal["delay", "decay", "constant"]
KINDS = ("delay", "decay", "constant")


def lambda_delay(t: float, center: float = 3000.0, scale: float = 1.0) -> float:
    """Delayed weight lambda_delay(t) = 0.5 + arctan((t - center) / scale) / pi.

    The paper's lambda_delay(t) = 0.5 + arctan(t - 3000)/pi: rises from 0 to 1 around
    ``center`` (0.5 there), over a width of about ``scale`` steps.
    """
    return 0.5 + math.atan((float(t) - center) / scale) / math.pi


def lambda_decay(t: float, center: float = 10000.0, scale: float = 1000.0) -> float:
    """Decaying weight 0.5 - arctan((t - center) / scale) / pi, the paper's
    lambda_seg(t) = lambda_edge(t) = 0.5 - arctan((t - 10000)/1000)/pi: falls from about 1 to 0."""
    return 0.5 - math.atan((float(t) - center) / scale) / math.pi


@dataclass(frozen=True)
class Schedule:
    """A loss weight as a function of the training step t.

    ``kind="delay"`` -> ``value * lambda_delay(t, center, scale)``, ``kind="decay"`` ->
    ``value * lambda_decay(t, center, scale)``, ``kind="constant"`` -> ``value`` for every t
    (the "Constant lambda_vox" / "Constant lambda_edge" ablations). ``value`` defaults to 1, the
    paper's amplitude; shrinking ``center`` and ``scale`` keeps the shape for short runs.
    """

    kind: ScheduleKind = "constant"
    center: float = 0.0
    scale: float = 1.0
    value: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"Schedule.kind: expected one of {KINDS}, got {self.kind!r}")
        if not self.scale > 0:
            raise ValueError(f"Schedule.scale: must be > 0, got {self.scale!r}")

    def __call__(self, t: float) -> float:
        if self.kind == "delay":
            return self.value * lambda_delay(t, self.center, self.scale)
        if self.kind == "decay":
            return self.value * lambda_decay(t, self.center, self.scale)
        return float(self.value)

    @classmethod
    def from_config(cls, spec: Schedule | dict | float | int, name: str = "schedule") -> Schedule:
        """Build from a Schedule, a mapping of its fields (YAML), or a number (a constant)."""
        if isinstance(spec, Schedule):
            return spec
        if isinstance(spec, bool):
            raise ValueError(f"{name}: expected a dict of Schedule fields or a number, got {spec!r}")
        if isinstance(spec, int | float):
            return cls(kind="constant", value=float(spec))
        if isinstance(spec, dict):
            unknown = set(spec) - {"kind", "center", "scale", "value"}
            if unknown:
                raise ValueError(f"{name}: unknown Schedule fields {sorted(unknown)}")
            try:
                return cls(**{k: (v if k == "kind" else float(v)) for k, v in spec.items()})
            except (TypeError, ValueError) as err:
                raise ValueError(f"{name}: {err}") from err
        raise ValueError(f"{name}: expected a dict of Schedule fields or a number, got {type(spec).__name__}")


#: The paper's schedules (Section 3).
PAPER_DELAY = Schedule(kind="delay", center=3000.0, scale=1.0)
PAPER_SEG = Schedule(kind="decay", center=10000.0, scale=1000.0)
PAPER_EDGE = Schedule(kind="decay", center=10000.0, scale=1000.0)
