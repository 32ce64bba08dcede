"""The ``gnnreg`` and ``lightning`` console scripts.

``gnnreg fit|validate|test|predict`` is a LightningCLI (``--config``, ``--print_config``, dotted
overrides such as ``--trainer.max_steps 200``); ``lightning`` is the same CLI under the name users
type. The tool subcommands (``phantom``, ``prepare``, ...) are plain argparse/jsonargparse
programs; every one has ``--help``. Bad input ends with a one-line ``error: <file>: <problem>``
and exit status 2.
"""

from __future__ import annotations

import os
import sys

# scipy.spatial (Delaunay transforms in the interpolator) oversubscribes OpenBLAS threads on small
# machines, many times slower than one thread. Set before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from gnnreg.cli.data import TOOLS as DATA_TOOLS  # noqa: E402 -- after the thread setting

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")
TOOLS = {
    **DATA_TOOLS,
    "evaluate": "evaluate trained models (and NiftyReg) as the paper does: TRE, Dice/HD/ASSD, tables, figures",
    "segment": "segment one vertebra of a CT with a trained model: mask (original grid) and labelled mesh",
    "transfer": "carry landmarks / planned trajectories (CSV or Slicer .mrk.json) from one CT to another",
    "demo": "the main job on embedded data: phantoms -> prepare -> train -> evaluate -> tables",
    "experiment": "run the ablations/baselines of Table 3 (run, all, aggregate, sweep-agent)",
    "subregions": "propose the 9 cutting planes (sub-region labels) of a vertebra mask, or re-label from planes",
    "report": "write a results document with its provenance from a run folder (and the README's results block)",
    "correspond": "carry each CT's points to every other CT of a list (all ordered pairs), one inference per CT",
    "model": "model build: rebuild the shipped model (phantoms -> fit -> strip -> evaluate) and write its card",
}


def _fail(exc: Exception) -> int:
    print(f"error: {exc}", file=sys.stderr)
    return 2


def _disk_full(exc: OSError) -> int:
    """A full disk met by a writer outside :mod:`gnnreg.atomic` (a library's own file): one line too."""
    import errno

    if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
        raise exc
    return _fail(f"{exc.filename or 'a file'}: no space left on device")


def _usage() -> str:
    lines = ["usage: gnnreg <command> [options]", "", "Lightning commands (LightningCLI):"]
    lines += [f"  {c:<10} see 'gnnreg {c} --help'" for c in LIGHTNING_SUBCOMMANDS]
    lines += ["", "Tools:"] + [f"  {c:<10} {d}" for c, d in TOOLS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    command, rest = argv[0], argv[1:]
    from gnnreg.machine import set_invocation

    set_invocation(["gnnreg", *argv])
    from gnnreg.runtime import retain_freed_memory

    retain_freed_memory()  # big tensors: reuse freed pages instead of faulting them in again
    from data_modules.errors import DataError
    from gnnreg.experiments.runs import SIGTERM_STATUS, RunInterrupted

    if command in LIGHTNING_SUBCOMMANDS:
        from gnnreg.experiments.runs import run_lightning

        try:
            run_lightning([command, *rest])
        except DataError as exc:  # bad data, an unreadable checkpoint, a full disk: one line, no traceback
            return _fail(exc)
        except OSError as exc:
            return _disk_full(exc)
        except RunInterrupted:
            print(f"error: gnnreg {command} interrupted by SIGTERM; resume a fit from its last periodic "
                  "checkpoint with --ckpt_path last", file=sys.stderr)
            return SIGTERM_STATUS
        return 0
    from gnnreg.cli.batch import cmd_correspond
    from gnnreg.cli.data import cmd_phantom, cmd_prepare
    from gnnreg.cli.demo import cmd_demo
    from gnnreg.cli.evaluate import cmd_evaluate
    from gnnreg.cli.experiments import cmd_experiment
    from gnnreg.cli.model import cmd_model
    from gnnreg.cli.subregions import cmd_subregions
    from gnnreg.cli.transfer import cmd_segment, cmd_transfer
    from gnnreg.evaluation.results_doc import cmd_report

    handlers = {"phantom": cmd_phantom, "prepare": cmd_prepare, "evaluate": cmd_evaluate,
                "subregions": cmd_subregions, "demo": cmd_demo,
                "segment": cmd_segment, "transfer": cmd_transfer, "experiment": cmd_experiment,
                "report": cmd_report, "correspond": cmd_correspond, "model": cmd_model}
    if command not in handlers:
        print(_usage(), file=sys.stderr)
        print(f"\nerror: unknown command {command!r}", file=sys.stderr)
        return 2
    try:
        return handlers[command](rest)
    except RunInterrupted as exc:  # a fit inside 'gnnreg demo' stopped by SIGTERM
        print(f"error: {exc}; re-run the same command to resume", file=sys.stderr)
        return SIGTERM_STATUS
    except (DataError, FileNotFoundError, ValueError) as exc:
        return _fail(exc)
    except OSError as exc:
        return _disk_full(exc)


def lightning_main() -> int:
    """The ``lightning`` console script: the same LightningCLI as ``gnnreg fit|validate|...``."""
    return main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
