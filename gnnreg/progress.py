"""Progress that reads well on a terminal AND in a log file.

On a terminal a live bar (tqdm); when stdout/stderr is not a terminal (CI, a cluster job, ``| tee``),
plain lines instead of carriage-return updates: one when a stage starts, one every
``every_percent`` percent and one at its end. :class:`LineProgress` does the same for Lightning's
training loop; :func:`quiet_lightning` says Lightning's tip banners and repeated warnings once.
"""

from __future__ import annotations

import logging
import sys
import time
import warnings
from collections.abc import Iterable, Iterator

from lightning.pytorch.callbacks import Callback

__all__ = ["LineProgress", "bar", "interactive", "progress", "quiet_lightning", "say"]


def interactive(stream=None) -> bool:
    """True when ``stream`` (default: stderr) is a terminal."""
    stream = stream or sys.stderr
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class _Lines:
    """The non-terminal progress of one stage: a line at the start, every few percent, at the end."""

    def __init__(self, total: int | None, desc: str, unit: str, every_percent: float, stream):
        self.total, self.desc, self.unit, self.stream = total, desc, unit, stream
        self.step = max(1.0, float(every_percent))
        self.n, self.next_pct, self.t0 = 0, self.step, time.perf_counter()
        print(f"{desc}: started ({total if total is not None else '?'} {unit})", file=stream, flush=True)

    def update(self, n: int = 1) -> None:
        self.n += n
        if not self.total:
            return
        pct = 100.0 * self.n / self.total
        if pct >= self.next_pct and self.n < self.total:
            print(f"{self.desc}: {self.n}/{self.total} {self.unit} ({pct:.0f}%, "
                  f"{time.perf_counter() - self.t0:.0f} s)", file=self.stream, flush=True)
            while self.next_pct <= pct:
                self.next_pct += self.step

    def close(self) -> None:
        print(f"{self.desc}: done, {self.n} {self.unit} in {time.perf_counter() - self.t0:.1f} s",
              file=self.stream, flush=True)


def progress(items: Iterable, desc: str, total: int | None = None, unit: str = "it", every_percent: float = 10.0,
             stream=None) -> Iterator:
    """Iterate ``items`` with a bar on a terminal, plain lines otherwise (see the module docstring)."""
    yield from bar(items, desc, total, unit, every_percent=every_percent, stream=stream)


class _LineBar:
    """What the code uses of a tqdm bar, printing :class:`_Lines` instead (a non-terminal output)."""

    def __init__(self, iterable, desc, total, unit, every_percent, stream):
        self.iterable = iterable
        self.lines = _Lines(total, desc, unit, every_percent, stream)

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.lines.update()
        self.lines.close()

    def update(self, n: int = 1) -> None:
        self.lines.update(n)

    def set_postfix_str(self, *args, **kwargs) -> None:
        pass

    set_postfix = set_postfix_str

    def close(self) -> None:
        pass


def bar(iterable: Iterable, desc: str = "", total: int | None = None, unit: str = "it", disable: bool = False,
        every_percent: float = 10.0, stream=None, **tqdm_kwargs):
    """A tqdm bar on a terminal; plain lines (start, every few percent, end) otherwise. Drop-in for
    ``tqdm(iterable, desc=, total=, unit=, disable=)`` where the code also calls ``set_postfix_str``."""
    stream = stream or sys.stderr
    total = total if total is not None else (len(iterable) if hasattr(iterable, "__len__") else None)
    if disable:
        from tqdm import tqdm

        return tqdm(iterable, disable=True)
    if interactive(stream):
        from tqdm import tqdm

        return tqdm(iterable, desc=desc, total=total, unit=unit, file=stream, **tqdm_kwargs)
    return _LineBar(iterable, desc, total, unit, every_percent, stream)


def say(message: str, stream=None) -> None:
    """One line that does not break a live bar (``tqdm.write`` on a terminal)."""
    stream = stream or sys.stdout
    if interactive(stream) or interactive(sys.stderr):
        from tqdm import tqdm

        tqdm.write(message, file=stream)
    else:
        print(message, file=stream, flush=True)


class LineProgress(Callback):
    """Lightning's progress as plain lines (for a non-terminal output): one line when fitting,
    validation or testing starts, one every ``every_percent`` percent of the training steps with
    the loss, one at the end."""

    def __init__(self, every_percent: float = 10.0, stream=None):
        self.every_percent = every_percent
        self.stream = stream
        self._lines: _Lines | None = None

    def _out(self):
        return self.stream or sys.stderr

    def on_train_start(self, trainer, pl_module):
        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else None
        self._lines = _Lines(total, "fit", "steps", self.every_percent, self._out())
        self._lines.n = int(trainer.global_step)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if self._lines is None:
            return
        before = self._lines.next_pct
        self._lines.update()
        if self._lines.next_pct != before:
            loss = trainer.callback_metrics.get("train/loss")
            if loss is not None:
                print(f"fit: step {trainer.global_step} train/loss {float(loss):.4g}", file=self._out(), flush=True)

    def on_train_end(self, trainer, pl_module):
        if self._lines is not None:
            self._lines.close()
            self._lines = None

    def on_validation_start(self, trainer, pl_module):
        if not trainer.sanity_checking:
            print(f"validation at step {trainer.global_step}", file=self._out(), flush=True)

    def on_test_start(self, trainer, pl_module):
        print("test: started", file=self._out(), flush=True)


class _Once(logging.Filter):
    """Pass each distinct message once; drop Lightning's tip banners after the first."""

    def __init__(self):
        super().__init__()
        self.seen: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        key = "tip" if "💡 Tip" in text or text.lstrip().startswith("Tip:") else text
        if key in self.seen:
            return False
        self.seen.add(key)
        return True


_ONCE = _Once()


def quiet_lightning() -> None:
    """Lightning's info lines and warnings said once per process (tip banners included)."""
    for name in ("lightning.pytorch", "lightning.fabric", "lightning.pytorch.utilities.rank_zero",
                 "lightning.fabric.utilities.rank_zero"):
        logger = logging.getLogger(name)
        if _ONCE not in logger.filters:
            logger.addFilter(_ONCE)
    warnings.filterwarnings("once", module=r"lightning\..*")
