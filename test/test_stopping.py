"""Clean stops of training runs (SIGTERM / SIGINT at any moment) and checkpoints sized to their content."""
import csv
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from torchrl_ctfde import stopping
from torchrl_ctfde.config import CheckpointConfig, EnvConfig, TrainConfig
from torchrl_ctfde.training import CHECKPOINT, build_components, build_env, variant_defaults
from torchrl_ctfde.training.builders import buffer_state_dict, load_buffer_state_dict, state_nbytes
from torchrl_ctfde.training.harness import write_checkpoint as _write_checkpoint

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "ctfde_mpc.py"
TOTAL = 400  # smoke: 80 frames per iteration, 5 iterations
SMOKE = ["experiment=smoke", f"collector.total_frames={TOTAL}", "logger.plots=false"]
MESSAGE = re.compile(r"stopped by (SIG\w+) at frame (\d+); checkpoint at frame (\d+); resume with resume=(\S+)")

# Runs examples/ctfde_mpc.py in this process after patching one phase of the trainer so that the
# process sends itself SIGTERM from inside that phase (the handler runs at once, mid-phase).
_DRIVER = textwrap.dedent(
    """
    import os, runpy, signal, sys
    import torch
    phase, script = sys.argv[1], sys.argv[2]
    sys.argv = [script] + sys.argv[3:]
    from torchrl_ctfde.envs import UAVPathfindingEnv
    from torchrl_ctfde.training import harness as trainer
    calls = {"n": 0}

    def hit(at, times=1):
        calls["n"] += 1
        if calls["n"] == at:
            for _ in range(times):
                os.kill(os.getpid(), signal.SIGTERM)

    if phase == "collection":  # the training env (4 envs; the validation env has 2), inside a rollout
        step = UAVPathfindingEnv._step
        def _step(self, td):
            if self.batch_size.numel() == 4:
                hit(30)
            return step(self, td)
        UAVPathfindingEnv._step = _step
    elif phase == "update":  # inside the loss's forward (its params.to_module contexts)
        from torchrl_ctfde.objectives import MultiStepDDPGLoss
        forward = MultiStepDDPGLoss.forward
        def _forward(self, td):
            hit(3)
            return forward(self, td)
        MultiStepDDPGLoss.forward = _forward
    elif phase == "evaluation":  # the first periodic validation (call 1 is the fixed-IFDS baseline)
        evaluate = trainer.evaluate_policy
        def _evaluate(*args, **kwargs):
            hit(2)
            return evaluate(*args, **kwargs)
        trainer.evaluate_policy = _evaluate
    elif phase == "checkpoint":  # two signals while the first checkpoint is being written
        save = torch.save
        def _save(obj, f, *args, **kwargs):
            if str(f).endswith("checkpoint.pt.tmp"):
                hit(1, times=2)
            return save(obj, f, *args, **kwargs)
        trainer.torch.save = _save
    runpy.run_path(script, run_name="__main__")
    """
)


def _steps(path):
    return [int(float(r[0])) for r in csv.reader(open(path)) if r]


def _caught_sigterm(pid: int) -> bool:
    """Whether the process has installed a SIGTERM handler (bit 15 of /proc/<pid>/status SigCgt)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    mask = int(re.search(r"SigCgt:\s*([0-9a-f]+)", text).group(1), 16)
    return bool(mask >> (signal.SIGTERM - 1) & 1)


def _children(pid: int) -> set:
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def _check_stopped(res_stderr: str, rc: int, run: Path, expected_rc: int = 0):
    assert rc == expected_rc, res_stderr[-3000:]
    lines = [m for m in map(MESSAGE.search, res_stderr.splitlines()) if m]
    assert len(lines) == 1, res_stderr[-3000:]
    name, at, ckpt_at, resume_dir = lines[0].groups()
    assert at == ckpt_at and Path(resume_dir) == run
    assert "Traceback" not in res_stderr, res_stderr[-3000:]
    saved = torch.load(run / "seed_0" / CHECKPOINT, weights_only=False)
    filled = saved["components"]["buffer"]["filled"]
    assert saved["frames"] == int(at) and (int(at) == 0 if filled is None else filled.shape[0] == int(at))
    return name, int(at)


def _resume_and_check_rows(run: Path):
    res = subprocess.run([sys.executable, str(EXAMPLE), f"hydra.run.dir={run}", *SMOKE, f"resume={run}"],
                         capture_output=True, text=True, cwd=run, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert torch.load(run / "seed_0" / CHECKPOINT, weights_only=False)["frames"] == TOTAL
    # one row per iteration, in order: no gap, no duplicate step
    assert _steps(run / "seed_0" / "scalars" / "train" / "sigma.csv") == list(range(80, TOTAL + 1, 80))
    value = _steps(run / "seed_0" / "scalars" / "loss" / "value.csv")
    assert value == sorted(set(value)) and value[-1] == TOTAL


@pytest.mark.parametrize("phase", ["start", "collection", "update", "evaluation", "checkpoint"])
def test_sigterm_at_any_moment_stops_cleanly_and_resumes_without_gaps(tmp_path, phase):
    args = [f"hydra.run.dir={tmp_path}", *SMOKE]
    if phase == "start":  # as soon as the script has its handler, before torch is imported
        proc = subprocess.Popen([sys.executable, str(EXAMPLE), *args], cwd=tmp_path,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 60
        while not _caught_sigterm(proc.pid) and time.time() < deadline and proc.poll() is None:
            time.sleep(0.005)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
        rc = proc.returncode
    else:
        res = subprocess.run([sys.executable, "-c", _DRIVER, phase, str(EXAMPLE), *args],
                             capture_output=True, text=True, cwd=tmp_path, timeout=600)
        err, rc = res.stderr, res.returncode
    name, at = _check_stopped(err, rc, tmp_path)
    assert name == "SIGTERM" and at < TOTAL
    if phase == "start":
        assert at == 0
    if phase == "checkpoint":  # the second signal, during the write, is absorbed and said so
        assert "SIGTERM ignored: already stopping" in err
    _resume_and_check_rows(tmp_path)


def test_sigint_exits_130_with_checkpoint(tmp_path):
    proc = subprocess.Popen([sys.executable, str(EXAMPLE), f"hydra.run.dir={tmp_path}", *SMOKE,
                             "collector.total_frames=40000"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sigma = tmp_path / "seed_0" / "scalars" / "train" / "sigma.csv"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not (sigma.exists() and sigma.stat().st_size):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=600)
    name, at = _check_stopped(err, proc.returncode, tmp_path, expected_rc=130)
    assert name == "SIGINT" and at >= 80


def test_sigterm_with_multi_collector_leaves_no_worker_running(tmp_path):
    proc = subprocess.Popen([sys.executable, str(EXAMPLE), f"hydra.run.dir={tmp_path}", *SMOKE,
                             "collector=multi", "collector.num_workers=2", "collector.total_frames=40000"],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sigma = tmp_path / "seed_0" / "scalars" / "train" / "sigma.csv"
    deadline = time.time() + 300
    workers = set()
    while time.time() < deadline and proc.poll() is None and not (sigma.exists() and sigma.stat().st_size):
        workers |= _children(proc.pid)
        time.sleep(0.2)
    workers |= _children(proc.pid)
    assert workers, "no worker process seen"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=600)
    _check_stopped(err, proc.returncode, tmp_path)
    deadline = time.time() + 30
    while time.time() < deadline and any(map(_alive, workers)):
        time.sleep(0.2)
    assert not any(map(_alive, workers)), "collector workers outlived the stopped run"


def _filled_parts(frames: int, buffer_size: int = 200_000):
    torch.manual_seed(0)
    cfg = TrainConfig(env=EnvConfig(num_envs=4, max_steps=20, seed=0), algo=variant_defaults("ctfde_mpc"))
    cfg.model.actor_cells = cfg.model.critic_cells = cfg.model.world_model_cells = [32]
    cfg.optim.buffer_size = buffer_size
    env = build_env(cfg.env, cfg.algo, seed=0)
    parts = build_components(cfg, env)
    with torch.no_grad():
        data = env.rollout(frames // 4, parts.policy, break_when_any_done=False).reshape(-1)
    parts.buffer.extend(data)
    return cfg, env, parts, data


@pytest.mark.parametrize("capacity", [200_000, 50])  # 50: the writer has wrapped around
def test_buffer_state_restores_the_same_sampled_batches(capacity):
    cfg, env, a, _ = _filled_parts(120, buffer_size=capacity)
    state = buffer_state_dict(a.buffer)
    b = build_components(cfg, env)
    load_buffer_state_dict(b.buffer, state)
    assert len(b.buffer) == len(a.buffer) == min(120, capacity)
    assert b.buffer._writer._cursor == a.buffer._writer._cursor
    for _ in range(3):
        torch.manual_seed(7)
        x = a.buffer.sample()
        torch.manual_seed(7)
        y = b.buffer.sample()
        torch.testing.assert_close(x["agents", "observation"], y["agents", "observation"])
        torch.testing.assert_close(x["next", "agents", "reward"], y["next", "agents", "reward"])
    # the next writes land at the same places
    more = a.buffer[:10].clone()
    a.buffer.extend(more)
    b.buffer.extend(more)
    torch.testing.assert_close(a.buffer[:]["agents", "observation"], b.buffer[:]["agents", "observation"])


def test_load_buffer_state_refuses_more_frames_than_capacity():
    cfg, env, a, _ = _filled_parts(120)
    cfg.optim.buffer_size = 40
    b = build_components(cfg, env)
    with pytest.raises(ValueError, match="optim.buffer_size=40"):
        load_buffer_state_dict(b.buffer, buffer_state_dict(a.buffer))


def test_checkpoint_size_follows_frames_not_capacity(tmp_path):
    k = 400
    cfg, env, parts, data = _filled_parts(k)
    state = parts.state_dict()
    frames_bytes = state_nbytes(data)
    network_bytes = sum(state_nbytes(v) for key, v in state.items() if key != "buffer")
    _write_checkpoint({"frames": k, "components": state}, tmp_path, keep=1, previous_frames=None)
    size = (tmp_path / CHECKPOINT).stat().st_size
    assert size <= 2 * (frames_bytes + network_bytes), (size, frames_bytes, network_bytes)
    full = tmp_path / "full.pt"
    torch.save(parts.buffer.state_dict(), full)  # TorchRL's own state: the whole 200,000-frame storage
    assert full.stat().st_size > 100 * size


def test_keep_removes_checkpoints_beyond_keep(tmp_path):
    previous = None
    for frames in (100, 200, 300, 400):
        _write_checkpoint({"frames": frames, "x": torch.zeros(3)}, tmp_path, keep=3, previous_frames=previous)
        previous = frames
    names = sorted(p.name for p in tmp_path.glob("checkpoint*.pt"))
    assert names == ["checkpoint.pt", "checkpoint_200.pt", "checkpoint_300.pt"]
    assert torch.load(tmp_path / CHECKPOINT)["frames"] == 400
    assert torch.load(tmp_path / "checkpoint_300.pt")["frames"] == 300
    _write_checkpoint({"frames": 500}, tmp_path, keep=1, previous_frames=400)
    assert sorted(p.name for p in tmp_path.glob("checkpoint*.pt")) == ["checkpoint.pt"]


def test_checkpoint_config_ranges():
    with pytest.raises(ValueError, match="checkpoint.keep must be >= 1"):
        CheckpointConfig(keep=0)
    with pytest.raises(ValueError, match="checkpoint.interval_frames must be >= 1"):
        CheckpointConfig(interval_frames=0)


def test_handler_records_signals_instead_of_raising():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)  # SIG_IGN under nohup
    assert stopping.install()
    try:
        os.kill(os.getpid(), signal.SIGINT)  # the default handler would raise KeyboardInterrupt
        assert stopping.requested() == signal.SIGINT
        os.kill(os.getpid(), signal.SIGTERM)  # the first one is kept
        assert stopping.requested() == signal.SIGINT
        err = stopping.TrainingStopped(signal.SIGINT, 160, "/tmp/run")
        assert err.exit_status == 130 and str(err) == (
            "stopped by SIGINT at frame 160; checkpoint at frame 160; resume with resume=/tmp/run")
        assert stopping.exit_status(signal.SIGTERM) == 0
    finally:
        stopping.uninstall()
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert stopping.requested() is None


def test_resuming_a_finished_run_logs_nothing_twice(tmp_path):
    args = [sys.executable, str(EXAMPLE), f"hydra.run.dir={tmp_path}", *SMOKE]
    assert subprocess.run(args, capture_output=True, cwd=tmp_path, timeout=600).returncode == 0
    rows = {f: _steps(f) for f in (tmp_path / "seed_0" / "scalars").rglob("*.csv")}
    res = subprocess.run([*args, f"resume={tmp_path}"], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert {f: _steps(f) for f in rows} == rows  # e.g. the final eval/return row is not written again


def test_training_stopped_pickles_and_rotation_ignores_other_names(tmp_path):
    import pickle

    err = pickle.loads(pickle.dumps(stopping.TrainingStopped(signal.SIGTERM, 80, "/tmp/run")))
    assert err.frames == 80 and err.exit_status == 0 and "frame 80" in str(err)
    torch.save({}, tmp_path / "checkpoint_best.pt")
    torch.save({"frames": 999}, tmp_path / "checkpoint_200.pt")  # a stale file of another run
    previous = None
    for frames in (100, 200, 300):
        _write_checkpoint({"frames": frames}, tmp_path, keep=2, previous_frames=previous)
        previous = frames
    assert sorted(p.name for p in tmp_path.glob("checkpoint*.pt")) == ["checkpoint.pt", "checkpoint_200.pt", "checkpoint_best.pt"]
    assert torch.load(tmp_path / "checkpoint_200.pt")["frames"] == 200  # this run's, not the stale one
