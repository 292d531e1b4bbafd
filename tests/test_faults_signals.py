"""Faults a cluster job meets (issue 27, docs/failure-modes.md "Signals, options and writes"):
a stop signal (SLURM's SIGTERM, Ctrl-C, SLURM's --signal USR1) in the middle of training, a data
error inside a DataLoader worker, a write to a full, read-only or forbidden disk, a NaN or infinite
option. The ids (S1, S2, ...) are the rows of that table."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch
from fault_helpers import one_line_error
from test_engine import _train
from test_faults_resume import STEPS, KillAt, StepEpochs, _config

from cam4docc.errors import Interrupted

#: How the command ends on each stop signal: the status a shell gives a process the signal killed
EXIT_STATUS = {signal.SIGTERM: 143, signal.SIGINT: 130, signal.SIGUSR1: 138}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from test_data import make_built_root
    from test_engine import ENGINE_GRID

    built = tmp_path_factory.mktemp("signals") / "built"
    make_built_root(built, num_sequences=3, grid=ENGINE_GRID, box_size=(2.0, 2.4, 1.2))
    return built


@pytest.fixture(scope="module")
def full_losses(root, tmp_path_factory):
    """The uninterrupted run's loss at every step (3 epochs of 3 batches)."""
    losses = StepEpochs()
    _train(_config(), root, tmp_path_factory.mktemp("full"), callbacks=[losses])
    return losses


def _assert_resumes_exactly(root, out, full_losses, saved: int, *overrides: str) -> None:
    resumed = StepEpochs()
    result = _train(_config(5, *overrides), root, out, resume="last", callbacks=[resumed])
    # (with gradient accumulation, a micro-batch that does not step logs its loss under the step before)
    later_steps = sorted(step for step in resumed.losses if step > saved)
    assert result["global_step"] == STEPS and later_steps == list(range(saved + 1, STEPS + 1))
    assert min(resumed.losses) >= saved
    for later in later_steps:  # the same loss, under the same epoch, as the run that went through
        assert resumed.losses[later] == pytest.approx(full_losses.losses[later], rel=1e-6, abs=1e-7), later
        assert resumed.epochs[later] == full_losses.epochs[later], later


#: A child process: `cam4docc train` (the test engine's small model) that, when the step
#: `--wait-at` begins, writes OUT/waiting and waits for the test to signal its process group.
TRAIN_SCRIPT = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, {tests!r})
    import lightning as L
    import torch
    import cam4docc.engine.train as engine_train
    from cam4docc.cli import main
    from cam4docc.engine.preempt import StopOnSignal
    from test_engine import ContractLoss, ContractModel
    from test_faults_resume import _config

    class WaitForSignal(L.Callback):
        def on_train_batch_start(self, trainer, *args):
            if trainer.global_step == {wait_at}:
                stop = next(c for c in trainer.callbacks if isinstance(c, StopOnSignal))
                open(os.path.join({out!r}, "waiting"), "w").close()
                deadline = time.time() + 120
                while stop.signals.received is None and time.time() < deadline:
                    time.sleep(0.01)

    engine_train.load_experiment = lambda *args: _config(5, "data.workers=2")  # every 5 steps, as in issue 27
    plain_train = engine_train.train

    def contract_train(config, root, out, resume=None):
        torch.manual_seed(0)
        return plain_train(config, root, out, resume=resume, callbacks=[WaitForSignal()],
                           model=ContractModel(config), loss=ContractLoss(()))

    engine_train.train = contract_train
    sys.exit(main(["train", "--data", {root!r}, "--out", {out!r}]))
""")


@pytest.mark.parametrize("signum", [
    pytest.param(signal.SIGTERM, id="S1 SIGTERM (SLURM pre-emption, scancel)"),
    pytest.param(signal.SIGINT, id="S2 SIGINT (Ctrl-C)"),
    pytest.param(signal.SIGUSR1, id="S3 SIGUSR1 (sbatch --signal=USR1@120)"),
])
def test_signal_mid_epoch_with_workers_saves_the_step_and_resumes_exactly(root, full_losses, tmp_path, signum):
    """A real signal to the whole process group (as SLURM and a terminal send it: the loader's
    two workers get it too) while step 5 (the middle of epoch 1) trains; checkpoints every 5
    steps would have saved none at step 5."""
    out = tmp_path / "run"
    out.mkdir()
    script = TRAIN_SCRIPT.format(tests=os.path.dirname(__file__), wait_at=4, root=str(root), out=str(out))
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             env={**os.environ, "OMP_NUM_THREADS": "1"}, start_new_session=True)
    try:
        deadline = time.time() + 300
        while not (out / "waiting").exists() and child.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        os.killpg(child.pid, signum)
        _, stderr = child.communicate(timeout=300)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    stderr = stderr.decode()
    assert child.returncode == EXIT_STATUS[signum], stderr[-3000:]
    last = out / "checkpoints" / "last.ckpt"
    assert f"cam4docc train: {signum.name} at step 5: stopped; checkpoint {last} at step 5" in stderr, stderr[-3000:]
    assert "Traceback" not in stderr and "DataLoader worker" not in stderr, stderr[-3000:]
    result = json.loads((out / "result.json").read_text())
    assert (result["status"], result["global_step"], result["signal"]) == ("interrupted", 5, signum.name)
    assert result["checkpoint_step"] == 5 and result["checkpoint"] == str(last)
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 5
    _assert_resumes_exactly(root, out, full_losses, 5, "data.workers=2")


def test_resume_auto_starts_a_first_run_and_resumes_a_requeued_one(tmp_path):
    """S1's job script: `--resume auto` is `--resume` when last.ckpt exists, else a new run."""
    from cam4docc.engine.train import resume_path

    assert resume_path("auto", tmp_path) is None
    (tmp_path / "last.ckpt").write_bytes(b"")
    assert resume_path("auto", tmp_path) == tmp_path / "last.ckpt" == resume_path("last", tmp_path)


class SignalAt(KillAt):
    """Sends ``signum`` to this process (``count`` times) when ``hook`` is reached at ``step``."""

    def __init__(self, hook: str, step: int, signum: int = signal.SIGTERM, count: int = 1):
        super().__init__(hook, step)
        self.signum, self.count = signum, count

    def act(self):
        for _ in range(self.count):
            os.kill(os.getpid(), self.signum)


@pytest.mark.parametrize("hook, step, saved, extra", [
    pytest.param("on_validation_start", 3, 3, (), id="S4 in validation: stops there, last.ckpt of step 3"),
    pytest.param("on_train_epoch_end", 6, 6, ("trainer.limit_val_batches=0",), id="S4 at an epoch's end"),
    pytest.param("on_train_batch_start", 7, 8, ("trainer.accumulate=2",), id="S4 inside an accumulation"),
])
def test_signal_between_steps_stops_at_a_checkpoint_it_resumes_from(root, full_losses, tmp_path, hook, step,
                                                                    saved, extra):
    """S4: the signal comes where last.ckpt already holds the step (after an epoch's last batch),
    or in the middle of a gradient accumulation (it stops after the optimizer step)."""
    if "trainer.accumulate=2" in extra:
        full_losses = StepEpochs()
        _train(_config(5, *extra), root, tmp_path / "full", callbacks=[full_losses])
    with pytest.raises(Interrupted, match=rf"SIGTERM at step {saved}: stopped; checkpoint .*last.ckpt at step {saved}"):
        _train(_config(5, *extra), root, tmp_path, callbacks=[SignalAt(hook, step)])
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == saved
    assert json.loads((tmp_path / "result.json").read_text())["status"] == "interrupted"
    _assert_resumes_exactly(root, tmp_path, full_losses, saved, *extra)


def test_second_signal_stops_at_once_keeping_the_last_checkpoint(root, tmp_path):
    """S5: a second Ctrl-C does not wait for the step: the step under way is lost, the last
    checkpoint (step 3, the epoch's end) stays whole."""
    before = signal.getsignal(signal.SIGINT)  # SIG_IGN where the suite runs as a background job (`&`)
    with pytest.raises(Interrupted, match=r"SIGINT at step 4: stopped; no checkpoint of step 4: .*last.ckpt is of "
                                          r"step 3") as stop:
        _train(_config(5), root, tmp_path, callbacks=[SignalAt("on_train_batch_start", 4, signal.SIGINT, count=2)])
    assert stop.value.exit_status == 130
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 3
    assert json.loads((tmp_path / "result.json").read_text())["checkpoint_step"] == 3
    assert signal.getsignal(signal.SIGINT) == before  # the handlers are given back


# --------------------------------------------------------------------------- errors in loader workers
@pytest.fixture
def contract_cli(monkeypatch):
    """``use(*overrides)``: from then on ``cam4docc train`` trains the test engine's small model
    with ``_config(5, *overrides)``."""
    import cam4docc.engine.train as engine_train

    def use(*overrides):
        monkeypatch.setattr(engine_train, "load_experiment", lambda *args: _config(5, *overrides))
        monkeypatch.setattr(engine_train, "train", lambda config, data, out, resume=None: _train(config, data, out))

    return use


@pytest.fixture(scope="module")
def broken_root(root, tmp_path_factory):
    """``root`` with its second train sequence's npz truncated."""
    import shutil

    broken = shutil.copytree(root, tmp_path_factory.mktemp("broken") / "built")
    npz = sorted((broken / "train").glob("*.npz"))[1]
    npz.write_bytes(npz.read_bytes()[:100])
    return broken


@pytest.fixture(scope="module")
def checkpoint(root, tmp_path_factory):
    """An (untrained) checkpoint of a small OCFNet for ``root``, as ``predict --ckpt`` reads it."""
    from test_data import CAMERAS

    from cam4docc.config import to_dict
    from cam4docc.engine.config import load_experiment
    from cam4docc.engine.train import adopt_built_grid
    from cam4docc.models import build_model

    config = adopt_built_grid(load_experiment("tiny", [
        "model.image_size=[16, 32]", f"model.cameras={list(CAMERAS)}", "model.num_past=1", "model.num_future=2",
        "model.voxel_factor=2", "model.depth_bins=[0.5, 8.5, 1.0]", "model.voxel_encoder_strides=[1, 1, 2, 2]"]), root)
    state = build_model(config.model).state_dict()
    path = tmp_path_factory.mktemp("ckpt") / "small.ckpt"
    torch.save({"state_dict": {f"model.{k}": v for k, v in state.items()}, "cam4docc": {"config": to_dict(config)}},
               path)
    return path


def test_data_error_in_a_loader_worker_is_one_line(broken_root, checkpoint, tmp_path, capsys, contract_cli):
    """S6: a data error raised in a DataLoader worker (the tiny preset's data.workers: 2, predict
    --workers 2) is printed as the worker's own line naming the file, not torch's 19-38 lines."""
    from cam4docc.data import DataConfig, OccupancyDataset, make_loader
    from cam4docc.engine.train import adopt_built_grid
    from cam4docc.errors import one_line_message

    npz = sorted((broken_root / "train").glob("*.npz"))[1]
    spec = adopt_built_grid(_config(5), broken_root).input_spec()
    loader = make_loader(OccupancyDataset(broken_root, "train", 1, spec, DataConfig(augment=False, workers=2)),
                         DataConfig(augment=False, workers=2), shuffle=False)
    with pytest.raises(ValueError) as error:
        list(loader)
    assert "Original Traceback" in str(error.value) and len(str(error.value).splitlines()) > 10
    assert one_line_message(error.value).startswith(f"{npz}: "), one_line_message(error.value)
    contract_cli("data.workers=2")
    one_line_error(capsys, ["train", "--data", str(broken_root), "--out", str(tmp_path / "run")],
                   rf"^cam4docc train: error: {npz}: ")
    one_line_error(capsys, ["predict", "--ckpt", str(checkpoint), "--data", str(broken_root), "--out",
                            str(tmp_path / "pred"), "--split", "train", "--workers", "2"],
                   rf"^cam4docc predict: error: {npz}: ")


# --------------------------------------------------------------------------- writes
def _fail_with(code: int, named: bool = False):
    def fail(*args, **kwargs):  # a write() names no file; open(), mkstemp() name theirs
        raise OSError(code, os.strerror(code), *(["/somewhere/.tmp"] if named else []))
    return fail


@pytest.fixture
def full_disk(monkeypatch):
    """Every write of a file's bytes fails as on a full file system (ENOSPC, no file name)."""
    import pathlib
    import zipfile

    monkeypatch.setattr(pathlib.Path, "write_bytes", _fail_with(errno.ENOSPC))  # JSON and YAML (io.atomic)
    monkeypatch.setattr(zipfile.ZipFile, "writestr", _fail_with(errno.ENOSPC))  # npz members (io.atomic)


@pytest.fixture
def read_only(monkeypatch):
    """Every new file fails as on a read-only file system (EROFS, naming a temporary file)."""
    import types

    monkeypatch.setattr("cam4docc.io.atomic.tempfile", types.SimpleNamespace(mkstemp=_fail_with(errno.EROFS, True)))


def _build_args(tmp_path):
    from fault_helpers import build_args, write_source

    return build_args(write_source(tmp_path / "src"), tmp_path / "out")


@pytest.mark.parametrize("fault, pattern", [
    pytest.param("full_disk", r"No space left on device \(ENOSPC\); free space on that file system", id="S7"),
    pytest.param("read_only", r"Read-only file system \(EROFS\); the file system is read-only", id="S8"),
])
def test_write_errors_of_every_command_are_one_line(root, checkpoint, tmp_path, capsys, contract_cli, request,
                                                    fault, pattern):
    """S7, S8: build, predict and train on a full or read-only --out: one line naming the file and what to do."""
    build = _build_args(tmp_path)  # the tiny nuScenes source, before the disk fills up
    contract_cli()
    request.getfixturevalue(fault)
    out = tmp_path / "out"
    one_line_error(capsys, build, rf"^cam4docc build: error: {out}/\S+: {pattern}")
    one_line_error(capsys, ["predict", "--ckpt", str(checkpoint), "--data", str(root), "--out", str(tmp_path / "p"),
                            "--split", "train", "--workers", "0"],
                   rf"^cam4docc predict: error: {tmp_path}/p/\S+: {pattern}")
    one_line_error(capsys, ["train", "--data", str(root), "--out", str(tmp_path / "run")],
                   rf"^cam4docc train: error: {tmp_path}/run/config.yaml: {pattern}")


@pytest.mark.parametrize("errno_name, pattern", [
    pytest.param("ENOSPC", r"No space left on device \(ENOSPC\); free space on that file system or choose another "
                 r"--out", id="S7 checkpoint on a full disk"),
    pytest.param("EROFS", r"Read-only file system \(EROFS\); the file system is read-only: choose a writable --out",
                 id="S8 checkpoint on a read-only disk"),
    pytest.param("EACCES", r"Permission denied \(EACCES\); fix its permissions", id="S9 checkpoint without permission"),
])
def test_checkpoint_write_error_is_one_line_and_keeps_the_last_checkpoint(root, tmp_path, capsys, monkeypatch,
                                                                           contract_cli, errno_name, pattern):
    """S7-S9 for checkpoints, in the middle of training: the error names last.ckpt and what to do;
    the previous last.ckpt stays whole."""
    contract_cli()
    run = tmp_path / "run"
    _train(_config(5, "trainer.max_steps=5"), root, run)
    last = run / "checkpoints" / "last.ckpt"
    import pathlib

    plain_write_bytes, fail = pathlib.Path.write_bytes, _fail_with(getattr(errno, errno_name))
    monkeypatch.setattr(pathlib.Path, "write_bytes",  # the checkpoint's write() fails (io.atomic)
                        lambda path, data: (fail if ".last.ckpt." in path.name else plain_write_bytes)(path, data))
    one_line_error(capsys, ["train", "--data", str(root), "--out", str(run)],
                   rf"^cam4docc train: error: {last}: {pattern}")
    assert torch.load(last, weights_only=True)["global_step"] == 5
    assert not [p for p in last.parent.iterdir() if p.name.endswith(".tmp")]


# --------------------------------------------------------------------------- options
@pytest.mark.parametrize("override, key", [
    pytest.param("optim.lr=.inf", "optim.lr", id="S10 inf"),
    pytest.param("trainer.max_minutes=.nan", "trainer.max_minutes", id="S10 nan"),
    pytest.param("model.grid.lower=[-3.2, -.inf, -0.8]", r"model.grid.lower\[1\]", id="S10 in a list"),
])
def test_non_finite_options_are_refused_naming_the_key(root, tmp_path, capsys, override, key):
    """S10: NaN / inf in a numeric option (here through `train`; config.py's layer for every command)."""
    one_line_error(capsys, ["train", "--data", str(root), "--out", str(tmp_path / "run"), override],
                   rf"^cam4docc train: error: {key}: must be a finite number, got -?(inf|nan)$")
