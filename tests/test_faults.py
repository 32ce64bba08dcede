"""Faults that must not lose work: a truncated checkpoint, a SIGKILL in the middle of a checkpoint write, two
runners on one results folder, a stale claim, a full disk (ENOSPC) in each kind of write, and a corrupt
checkpoint given to fit / evaluate / the experiment runner."""

from __future__ import annotations

import builtins
import errno
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from gnnreg.cli import main

ROOT = Path(__file__).resolve().parents[1]
SMOKE = str(ROOT / "configs" / "smoke.yaml")


def fit_args(phantom_root, cache, run, *extra):
    return ["fit", "--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir", str(cache),
            "--run_dir", str(run), "--wandb", "false", "--trainer.enable_progress_bar", "false",
            "--checkpoint_every_n_steps", "3", "--trainer.check_val_every_n_epoch", "1000", *extra]


@pytest.fixture(scope="module")
def fitted(phantom_root, tmp_path_factory):
    """A smoke fit of 6 steps with a checkpoint every 3: ``last.ckpt`` at step 6, the kept
    ``last.prev.ckpt`` at step 3."""
    tmp = tmp_path_factory.mktemp("faults")
    assert main(fit_args(phantom_root, tmp / "cache", tmp / "run", "--trainer.max_steps", "6")) == 0
    return tmp


def step_of(path: Path) -> int:
    return torch.load(path, map_location="cpu", weights_only=False)["global_step"]


def copy_run(fitted: Path, dest: Path) -> Path:
    shutil.copytree(fitted / "run", dest)
    return dest


def error_lines(err: str) -> list[str]:
    assert "Traceback" not in err, err[-3000:]
    return [line for line in err.splitlines() if line.startswith("error:")]


# --------------------------------------------------------------------------------------- checkpoints
def test_the_replaced_checkpoint_is_kept(fitted):
    ckpts = fitted / "run" / "checkpoints"
    assert step_of(ckpts / "last.ckpt") == 6 and step_of(ckpts / "last.prev.ckpt") == 3
    assert not [p for p in ckpts.iterdir() if p.name.startswith(".")], "a temporary file was left"


@pytest.mark.parametrize("size", [0, 1, 4096, "half", "minus1"])
def test_a_truncated_last_resumes_from_the_kept_previous_at_its_step(fitted, tmp_path, size):
    from gnnreg.checkpoint_io import resume_checkpoint

    ckpts = copy_run(fitted, tmp_path / "run") / "checkpoints"
    full = (ckpts / "last.ckpt").read_bytes()
    cut = {"half": len(full) // 2, "minus1": len(full) - 1}.get(size, size)
    (ckpts / "last.ckpt").write_bytes(full[:cut])
    warnings = []
    assert resume_checkpoint("last", ckpts, warnings.append) == ckpts / "last.prev.ckpt"
    assert len(warnings) == 1 and "\n" not in warnings[0], warnings
    assert warnings[0].startswith(f"warning: {ckpts / 'last.ckpt'}: not a readable checkpoint ({cut} bytes")
    assert warnings[0].endswith(f"resuming from {ckpts / 'last.prev.ckpt'} (global step 3)")
    assert (ckpts / "last.ckpt.unreadable").read_bytes() == full[:cut]  # out of the way, kept for a look


def test_fit_resumes_a_truncated_last_from_the_previous_one(phantom_root, fitted, tmp_path, capsys):
    run = copy_run(fitted, tmp_path / "run")
    last = run / "checkpoints" / "last.ckpt"
    last.write_bytes(last.read_bytes()[:1000])
    capsys.readouterr()
    assert main([*fit_args(phantom_root, fitted / "cache", run, "--trainer.max_steps", "4"),
                 "--ckpt_path", "last"]) == 0
    err = capsys.readouterr().err
    warned = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warned) == 1 and warned[0].endswith("(global step 3)"), err[-3000:]
    assert step_of(last) == 4
    rows = pd.read_csv(run / "metrics.csv").dropna(subset=["weight/delay"])
    assert rows["step"].min() == 3  # went on from the kept step-3 checkpoint, not from scratch


DRIVER = textwrap.dedent('''
    """Run gnnreg fit; the first write into a checkpoint folder that already holds last.ckpt stops after
    half of the bytes (by write() or sendfile()), touches the flag and waits to be killed."""
    import builtins, io, os, sys, time
    from pathlib import Path

    ckpts, flag = Path(sys.argv[1]).resolve(), Path(sys.argv[2])
    state = {"fds": set(), "written": 0}

    def trap():
        state["written"] = -1
        flag.write_text("paused")
        time.sleep(3600)

    def half(n):
        return max(1, (ckpts / "last.ckpt").stat().st_size // 2 - state["written"])

    class Trapped:
        def __init__(self, f):
            self._f = f
            state["fds"].add(f.fileno())
        def write(self, data):
            data = bytes(data)
            if state["written"] >= 0 and len(data) >= half(len(data)):
                self._f.write(data[:half(len(data))])
                self._f.flush()
                trap()
            state["written"] += len(data)
            return self._f.write(data)
        def __getattr__(self, name):
            return getattr(self._f, name)
        def __enter__(self):
            return self
        def __exit__(self, *exc):
            self._f.close()

    real_open, real_sendfile = builtins.open, os.sendfile

    def trapping_open(file, mode="r", *args, **kwargs):
        f = real_open(file, mode, *args, **kwargs)
        armed = state["written"] >= 0 and (ckpts / "last.ckpt").is_file()
        if armed and isinstance(file, (str, os.PathLike)) and "w" in mode and Path(file).resolve().parent == ckpts:
            return Trapped(f)
        return f

    def trapping_sendfile(out_fd, in_fd, offset, count):
        if out_fd in state["fds"] and state["written"] >= 0:
            n = half(count)
            if count >= n:
                real_sendfile(out_fd, in_fd, offset, n)
                trap()
            state["written"] += count
        return real_sendfile(out_fd, in_fd, offset, count)

    builtins.open = io.open = trapping_open
    os.sendfile = trapping_sendfile
    from gnnreg.cli import main

    sys.exit(main(sys.argv[3:]))
''')


def test_sigkill_during_a_checkpoint_write_leaves_a_loadable_last(phantom_root, fitted, tmp_path):
    """A fit is killed while writing its step-6 checkpoint (half of its bytes written) over the step-3
    ``last.ckpt``. Its temporary files go to another file system where there is one (``TMPDIR``), as a
    tmpfs ``/tmp`` beside a disk holding the runs would."""
    run, flag = tmp_path / "run", tmp_path / "paused"
    (tmp_path / "driver.py").write_text(DRIVER)
    env = os.environ | {"WANDB_MODE": "offline", "PYTHONPATH": str(ROOT)}
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK) and shm.stat().st_dev != tmp_path.stat().st_dev:
        tmpdir = shm / f"gnnreg-faults-{os.getpid()}"
        tmpdir.mkdir(exist_ok=True)
        env["TMPDIR"] = str(tmpdir)
    cmd = [sys.executable, str(tmp_path / "driver.py"), str(run / "checkpoints"), str(flag),
           *fit_args(phantom_root, fitted / "cache", run, "--trainer.max_steps", "6")]
    with open(tmp_path / "stderr.txt", "w") as stderr:
        proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=stderr)
        deadline = time.time() + 120
        while not flag.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    if env.get("TMPDIR"):
        shutil.rmtree(env["TMPDIR"], ignore_errors=True)
    assert flag.exists(), "the checkpoint write was never reached: " + (tmp_path / "stderr.txt").read_text()[-3000:]
    assert step_of(run / "checkpoints" / "last.ckpt") == 3
    from gnnreg.checkpoint_io import resume_checkpoint

    assert resume_checkpoint("last", run / "checkpoints", warn=pytest.fail) == run / "checkpoints" / "last.ckpt"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["last.ckpt"]  # the partial write removed


# -------------------------------------------------------------------------------------- run claims
def settings_for(tmp_path, **kwargs):
    from gnnreg.experiments.runs import RunSettings

    return RunSettings(profile="smoke", data_root=tmp_path, results=tmp_path / "results", wandb=False,
                       n_pairs=2, log=kwargs.pop("log"), **kwargs)


@pytest.fixture
def stub_runs(monkeypatch):
    """``run_experiment`` without the work: each fit and evaluation is recorded (the run folder's name)."""
    from gnnreg.experiments import runs

    calls = []
    monkeypatch.setattr(runs, "_cli", lambda args: calls.append(("fit", Path(args[args.index("--run_dir") + 1]))))
    monkeypatch.setattr(runs, "_evaluate", lambda options: calls.append(("evaluate", Path(options["out"]))))
    return calls


def write_claim(folder: Path, **fields) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    now = time.time()
    (folder / "CLAIM").write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "started": now,
                                              "heartbeat": now, "token": "other"} | fields))


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.mark.parametrize("stale", ["dead_pid", "old_heartbeat"])
def test_a_stale_claim_is_taken_over(tmp_path, stub_runs, stale):
    from gnnreg.experiments.runs import run_experiment, run_folder

    log = []
    settings = settings_for(tmp_path, log=log.append, claim_stale_after=60)
    folder = run_folder(settings, "ours", 0)
    if stale == "dead_pid":
        write_claim(folder, pid=dead_pid())
    else:
        write_claim(folder, host="elsewhere", pid=1, heartbeat=time.time() - 600)
    assert run_experiment("ours", 0, settings) == "done"
    taken = [line for line in log if "taking over the claim" in line]
    assert len(taken) == 1, log
    why = "on this host is gone" if stale == "dead_pid" else "no heartbeat for 600 s (limit 60 s)"
    assert taken[0].startswith(f"warning: {folder}: taking over the claim of ") and why in taken[0]
    assert [c for c, _ in stub_runs] == ["fit", "evaluate"] and (folder / "DONE").is_file()
    assert not (folder / "CLAIM").exists() and not (folder / "CLAIM.takeover").exists()


def test_a_live_claim_is_skipped_and_come_back_to_at_the_end(tmp_path, stub_runs):
    """``all``: a run another live runner holds is skipped, the next one run, then the held one waited for;
    the other runner finishes it meanwhile, so it is not fitted here."""
    from gnnreg.experiments.runs import run_all, run_folder

    log = []
    settings = settings_for(tmp_path, log=log.append, claim_stale_after=10)  # polled every second
    held = run_folder(settings, "ours", 0)
    write_claim(held)  # this process's pid: alive; another token: not this runner's claim

    def other_runner_finishes():
        while not any("[claimed]" in line and "waiting" in line for line in log):
            time.sleep(0.02)
        (held / "DONE").write_text("{}")
        (held / "CLAIM").unlink()

    helper = threading.Thread(target=other_runner_finishes)
    helper.start()
    status = run_all(settings, seeds=[0], only=["ours", "laplacian"])
    helper.join()
    assert status == {"laplacian/seed0": "done", "ours/seed0": "skipped"}, log
    assert [folder.parent.name for c, folder in stub_runs if c == "fit"] == ["laplacian"]
    claimed = [line for line in log if line.startswith("[claimed]")]
    assert claimed[0].startswith(f"[claimed] smoke/ours/seed0 by {socket.gethostname()}:{os.getpid()} since ")
    assert claimed[0].endswith("coming back to it at the end") and "waiting for it" in claimed[1]
    order = [line.split()[0] for line in log if line.startswith("[")]
    assert order.index("[done]") < order.index("[skip]")


def test_a_claim_file_is_created_exclusively(tmp_path):
    from gnnreg.experiments.claim import Claim, RunClaimed

    with Claim.acquire(tmp_path / "run", stale_after=60) as mine:
        info = json.loads(mine.path.read_text())
        assert {"host", "pid", "started", "heartbeat"} <= set(info) and info["pid"] == os.getpid()
        with pytest.raises(RunClaimed, match="claimed by"):
            Claim.acquire(tmp_path / "run", stale_after=60)
    assert not (tmp_path / "run" / "CLAIM").exists()


def test_the_heartbeat_is_refreshed(tmp_path):
    from gnnreg.experiments.claim import Claim, stale_reason

    with Claim.acquire(tmp_path / "run", stale_after=0.4) as mine:
        first = json.loads(mine.path.read_text())["heartbeat"]
        time.sleep(0.6)
        now = json.loads(mine.path.read_text())
        assert now["heartbeat"] > first and stale_reason(now, mine.path, 0.4) is None


@pytest.mark.slow
def test_two_experiment_runs_on_one_folder_fit_it_once(phantom_root, tmp_path):
    """Two ``gnnreg experiment run`` processes on one run folder, the second started once the first made the
    folder: one fits and evaluates it, the other reports the claim, waits and then skips the finished run."""
    args = [sys.executable, "-m", "gnnreg.cli", "experiment", "run", "ours", "--profile", "smoke", "--seed", "0",
            "--data-root", str(phantom_root), "--cache-dir", str(tmp_path / "cache"), "--results",
            str(tmp_path / "results"), "--no-wandb", "--n-pairs", "2"]
    env = os.environ | {"WANDB_MODE": "offline", "PYTHONPATH": str(ROOT)}
    folder = tmp_path / "results" / "smoke" / "ours" / "seed0"
    first = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 120
    while not folder.exists() and first.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    second = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    outs = {proc.pid: proc.communicate(timeout=600)[0] for proc in (first, second)}
    assert first.returncode == 0 and second.returncode == 0, "\n".join(out[-3000:] for out in outs.values())
    fitted_by = [pid for pid, out in outs.items() if "[fit] smoke/ours/seed0" in out]
    assert len(fitted_by) == 1, outs  # fitted once
    (waiter,) = set(outs) - set(fitted_by)
    assert outs[fitted_by[0]].count("[fit]") == 1 and "[done] smoke/ours/seed0" in outs[fitted_by[0]]
    assert "[evaluate]" not in outs[waiter]
    assert f"[claimed] smoke/ours/seed0 by {socket.gethostname()}:{fitted_by[0]} since " in outs[waiter]
    assert "[skip] smoke/ours/seed0 (DONE exists)" in outs[waiter]
    assert step_of(folder / "checkpoints" / "last.ckpt") == 4 and not (folder / "CLAIM").exists()


def test_aggregate_names_the_runs_it_left_out_and_why(tmp_path):
    from gnnreg.experiments.aggregate import aggregate
    from tests.test_experiments import fake_run

    prof = tmp_path / "results" / "smoke"
    fake_run(prof, "ours", 0, np.random.default_rng(0))
    write_claim(prof / "laplacian" / "seed0")                           # being run
    (prof / "no_disp_reg" / "seed0").mkdir(parents=True)
    (prof / "no_disp_reg" / "seed0" / "FIT_DONE").write_text("{}")      # fitted, evaluation not finished
    (prof / "classical_chamfer" / "seed0" / "checkpoints").mkdir(parents=True)
    (prof / "classical_chamfer" / "seed0" / "checkpoints" / "last.ckpt").write_bytes(b"")
    log = []
    tables = aggregate("smoke", tmp_path / "results", wandb=False, log=log.append)
    assert list(tables["table3_ablation"].mean.index) == ["Ours"]
    left = json.loads((prof / "runs_used.json").read_text())["left_out"]
    assert left["laplacian/seed0"].startswith(f"running: claimed by {socket.gethostname()}:{os.getpid()}")
    assert left["no_disp_reg/seed0"] == "fitted but not evaluated (no DONE)"
    assert left["classical_chamfer/seed0"] == "fit not finished (no FIT_DONE)"
    assert left["variable_ref/seed0"] == "not run"
    line = next(m for m in log if m.startswith("left out of the tables"))
    assert "laplacian/seed0 (running: claimed by" in line and "no_disp_reg/seed0 (fitted but not evaluated" in line


# ------------------------------------------------------------------------------------------ ENOSPC
class FullDisk:
    """A file whose writes find the disk full after writing half of what they were given."""

    def __init__(self, f):
        self._f = f

    def write(self, data):
        self._f.write(data[: len(data) // 2])
        self._f.flush()
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __iter__(self):
        return iter(self._f)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def disk_full_under(monkeypatch, folder: Path) -> None:
    """Every file opened for writing under ``folder`` from now on is a :class:`FullDisk`."""
    real_open, folder = builtins.open, Path(folder).resolve()

    def full_open(file, mode="r", *args, **kwargs):
        f = real_open(file, mode, *args, **kwargs)
        writing = any(c in mode for c in "wax+")
        if writing and isinstance(file, str | os.PathLike) and Path(file).resolve().is_relative_to(folder):
            return FullDisk(f)
        return f

    monkeypatch.setattr(builtins, "open", full_open)
    monkeypatch.setattr(io, "open", full_open)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def write_checkpoint(fitted, tmp_path, phantom_root):
    from gnnreg.checkpoint_io import SafeCheckpointIO

    ckpts = copy_run(fitted, tmp_path / "run") / "checkpoints"
    state = torch.load(ckpts / "last.ckpt", map_location="cpu", weights_only=False)
    return ckpts, ckpts / "last.ckpt", lambda: SafeCheckpointIO().save_checkpoint(state, ckpts / "last.ckpt")


def write_tables(fitted, tmp_path, phantom_root):
    from gnnreg.evaluation.tables import build_table, write_table

    rows = pd.DataFrame([{"method": "Ours", "case": f"c{i}", "metric": "Dice", "value": 0.5 + i / 10}
                         for i in range(3)])
    out = tmp_path / "tables"
    write_table(build_table(rows, {"Dice": "Dice"}), out, "table3")
    return out, out / "table3.md", lambda: write_table(build_table(rows.assign(value=0.9), {"Dice": "Dice"}), out,
                                                       "table3")


def write_mesh(fitted, tmp_path, phantom_root):
    from gnnreg.mesh.io import write_ply

    verts, faces = np.eye(3, dtype=np.float32), np.array([[0, 1, 2]])
    write_ply(tmp_path / "meshes" / "m.ply", verts, faces)
    return tmp_path / "meshes", tmp_path / "meshes" / "m.ply", lambda: write_ply(tmp_path / "meshes" / "m.ply",
                                                                                  verts * 2, faces)


def write_phantoms(fitted, tmp_path, phantom_root):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "earlier.txt").write_text("an earlier file")
    args = ["phantom", "--out", str(tmp_path / "data" / "new"), "--cases", "1", "--spacing", "4"]
    return tmp_path / "data", tmp_path / "data" / "new", lambda: main(args)


def write_cache(fitted, tmp_path, phantom_root):
    cache = tmp_path / "cache"
    shutil.copytree(fitted / "cache", cache)
    victim = next((cache / "samples").glob("*.npz"))
    victim.unlink()  # its case is prepared again: the first write of the re-run
    args = ["prepare", "--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir", str(cache)]
    return cache, victim, lambda: main(args)


WRITERS = {"checkpoint": write_checkpoint, "tables": write_tables, "mesh": write_mesh, "phantoms": write_phantoms,
           "cache": write_cache}


@pytest.mark.parametrize("kind", list(WRITERS))
def test_a_full_disk_is_one_line_naming_the_path_and_changes_nothing(kind, phantom_root, fitted, tmp_path,
                                                                     monkeypatch, capsys):
    from data_modules.errors import DataError
    from gnnreg.cli import _fail

    folder, named, write = WRITERS[kind](fitted, tmp_path, phantom_root)
    before = snapshot(folder)
    capsys.readouterr()
    disk_full_under(monkeypatch, folder)
    try:
        rc = write()
    except DataError as exc:  # a library call: what gnnreg's CLI prints for it
        rc = _fail(exc)
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert rc == 2 and error_lines(err) == [f"error: {named}: no space left on device (nothing was written; "
                                            "free some space and run again)"], err[-3000:]
    assert snapshot(folder) == before  # byte-identical, no partial or temporary file


# ----------------------------------------------------------------------------- a corrupt checkpoint
def test_fit_evaluate_and_the_runner_give_one_line_for_a_corrupt_checkpoint(phantom_root, fitted, tmp_path, capsys):
    from gnnreg.cli.experiments import cmd_experiment

    run = copy_run(fitted, tmp_path / "run")
    for name in ("last.ckpt", "last.prev.ckpt"):
        path = run / "checkpoints" / name
        path.write_bytes(path.read_bytes()[:2000])
    last = run / "checkpoints" / "last.ckpt"
    problem = "not a readable checkpoint (2000 bytes; truncated or corrupt: RuntimeError: PytorchStreamReader"
    capsys.readouterr()

    assert main([*fit_args(phantom_root, fitted / "cache", run, "--trainer.max_steps", "9"),
                 "--ckpt_path", "last"]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert line.startswith(f"error: {last}: {problem}") and "nor is any other checkpoint" in line

    assert main(["validate", "--config", SMOKE, "--data.root", str(phantom_root), "--data.cache_dir",
                 str(fitted / "cache"), "--run_dir", str(run), "--wandb", "false", "--ckpt_path", str(last)]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert line.startswith(f"error: {last}: {problem}")

    assert main(["evaluate", "--checkpoint", str(last), "--config", SMOKE, "--data.root", str(phantom_root),
                 "--data.cache_dir", str(fitted / "cache"), "--out", str(tmp_path / "eval")]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert line.startswith(f"error: {last}: {problem}")

    # the runner: a killed fit (no FIT_DONE) whose checkpoints are all unreadable
    folder = tmp_path / "results" / "smoke" / "ours" / "seed0"
    shutil.copytree(run / "checkpoints", folder / "checkpoints")
    shutil.copy(run / "config.yaml", folder / "config.yaml")
    assert cmd_experiment(["run", "ours", "--profile", "smoke", "--data-root", str(phantom_root), "--cache-dir",
                           str(fitted / "cache"), "--results", str(tmp_path / "results"), "--no-wandb"]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert line.startswith(f"error: {folder / 'checkpoints' / 'last.ckpt'}: {problem}")
    assert not (folder / "CLAIM").exists() and not (folder / "FIT_DONE").exists()
