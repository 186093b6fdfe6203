"""The small side files commands read beside their main input (a model's config.json, a
scenario's memory.counts_file): a FIFO in their place is refused by its kind before anything
opens it (an open of a FIFO blocks for ever), and a BOM does not make one unreadable."""

import os
import subprocess
import sys

import pytest
import torch
from hang_guard import fail_if_blocked

from perception.model import ModelError, load_model, model_config, save_tcn
from perception.tcn import CONFIG_NAME, Tcn, TcnConfig

SMALL = dict(channels=[8, 8], dilations=[1, 2], kernel_size=3, dropout=0.0, length=24)


def _fifo_config(tmp_path):
    torch.manual_seed(0)
    folder = save_tcn(Tcn(TcnConfig(**SMALL)), tmp_path / "m")
    (folder / CONFIG_NAME).unlink()
    os.mkfifo(folder / CONFIG_NAME)
    return folder


def test_a_model_config_that_is_a_fifo_is_refused_unopened(tmp_path):
    """TcnConfig.load read config.json with read_text: a FIFO of that name blocked every
    command that loads the model. Refused by its kind now, a ValueError naming the file (the
    loaders' ModelError); a folder and a symlink loop are named too."""
    folder = _fifo_config(tmp_path)
    with fail_if_blocked():
        with pytest.raises(ValueError, match=r"config\.json: not a regular file \(a FIFO\): "
                                             "no model config"):
            TcnConfig.load(folder / CONFIG_NAME)
        for load in (model_config, load_model):
            with pytest.raises(ModelError, match=r"config\.json: not a regular file \(a FIFO\)"):
                load(folder)
    with pytest.raises(ValueError, match=r"not a regular file \(a folder\)"):
        TcnConfig.load(tmp_path)
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    with pytest.raises(ValueError, match="loop.json: cannot read the model config: Too many "
                                         "levels of symbolic links"):
        TcnConfig.load(loop)
    with pytest.raises(FileNotFoundError, match="model config not found"):
        TcnConfig.load(tmp_path / "gone.json")


def test_simulate_with_a_counts_file_that_is_a_fifo_is_an_error_not_a_hang(tmp_path):
    """`simulate` with memory.counts_file a FIFO blocked for ever in perception.selection's
    notes on the file (read before the memory's loader, which checked is_file): one error line
    naming the file and its kind now. (In a process of its own, with a timeout: a regression
    fails there however the command treats its signals.)"""
    fifo = tmp_path / "counts.json"
    os.mkfifo(fifo)
    scenario = tmp_path / "s.yaml"
    scenario.write_text(f"Default:\n  memory:\n    counts_file: {fifo}\n")
    r = subprocess.run([sys.executable, "-m", "twin.cli", "simulate", "--scenario",
                        str(scenario), "--offset", "0"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert (f"ffc-twin: error: memory.counts_file: counts file {fifo}: not a regular file "
            "(a FIFO)") in r.stderr


def test_the_hang_guard_ends_a_blocked_open_whatever_holds_sigalrm(tmp_path):
    """`twin.cli.main` installs its own SIGALRM handler: the guard's alarm once never fired
    inside an in-process CLI run, and a regressed FIFO reader hung the suite."""
    import signal
    import time

    from hang_guard import Hung, fail_if_blocked

    fifo = tmp_path / "blocked.json"
    os.mkfifo(fifo)
    start = time.monotonic()
    old = signal.getsignal(signal.SIGALRM)
    try:
        with pytest.raises(Hung), fail_if_blocked(1):
            signal.signal(signal.SIGALRM, lambda *_: None)  # (as the CLI's interrupt retry)
            with open(fifo) as f:  # (blocks until a writer opens it: none will)
                f.read()
    finally:
        signal.signal(signal.SIGALRM, old)
    assert time.monotonic() - start < 10
