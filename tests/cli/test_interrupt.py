"""Ctrl-C in `dmpc train`: one line that says where the checkpoint is and how to go on, exit 130,
and the checkpoint left whole."""

import signal
import subprocess
import sys
import time

import pytest

from warp_dmpc.jobs.generate import GenerateConfig, generate
from warp_dmpc.learn.train import load_fhat


@pytest.mark.slow
def test_ctrl_c_in_train_says_how_to_resume(tmp_path):
    generate(GenerateConfig(robot="planar2", scenarios="a", episodes=2, max_duration=0.5), tmp_path / "d.zarr")
    out = tmp_path / "train"
    proc = subprocess.Popen([sys.executable, "-m", "warp_dmpc.cli", "train", str(tmp_path / "d.zarr"), "--out", str(out),
                             "--epochs", "100000", "--value-rounds", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not (out / "fhat.ckpt" / "meta.json").exists():  # the first epoch's checkpoint
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else "timeout"
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert f"interrupted; the checkpoints in {out} are whole: rerun the same command with --resume" in err
    assert "Traceback" not in err
    net, checkpoint = load_fhat(out / "fhat.ckpt")  # whole, and loads
    assert checkpoint.meta["progress"]["epoch"] >= 1
