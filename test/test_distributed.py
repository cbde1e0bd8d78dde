"""Tests of ``collector=ray``, the Ray backend of the tables' runner and the loopback-only local Ray.

One local Ray (``num_cpus=2``, started by the library's :func:`init_local_ray`) serves the module;
the hydra run joins it through ``collector.ray_address``.
"""
import csv
import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from torchrl_ctfde.config import CollectorConfig

import ray  # noqa: E402  the distributed extra (CI installs it: pip install -e ".[test,distributed]")

from tensordict import TensorDict  # noqa: E402

from torchrl_ctfde.evaluation import EvaluationTask, RowLog, ROW_FIELDS, evaluate_tasks, make_instances  # noqa: E402
from torchrl_ctfde.planners import FixedIFDSPolicy, ORCAPlanner  # noqa: E402
from torchrl_ctfde.ray_runtime import init_local_ray, ray_listeners  # noqa: E402
from torchrl_ctfde.training import CHECKPOINT, load_train_config, train  # noqa: E402
from torchrl_ctfde.training import maddpg as trainer_module  # noqa: E402
from torchrl_ctfde.training.ray_collection import CollectorWorkerLost  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def local_ray():
    """The module's local Ray, 2 CPUs, loopback only; yields its GCS address."""
    if ray.is_initialized():
        ray.shutdown()
    assert init_local_ray(num_cpus=2)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _steps(path: Path):
    return [int(float(r[0])) for r in csv.reader(open(path)) if r]


def _smoke_cfg(run_overrides=()):
    return load_train_config("experiment=smoke", "collector=ray", *run_overrides)


# ----------------------------------------------------------------------------- the local Ray
def test_library_local_ray_listens_on_loopback_only(local_ray):
    assert local_ray.split(":")[0] == "127.0.0.1"
    assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
    listeners = ray_listeners()
    names = {name for *_, name in listeners}
    assert {"gcs_server", "raylet"} <= names, names  # Ray's own servers are among those checked
    outside = [entry for entry in listeners if entry[0] not in ("127.0.0.1", "::1")]
    assert not outside, f"Ray listens beyond the loopback address: {outside}"


def test_collector_config_checks_the_ray_keys():
    assert CollectorConfig(kind="ray", ray_address="10.0.0.5:6379").ray_address == "10.0.0.5:6379"
    with pytest.raises(ValueError, match="collector.ray_address"):
        CollectorConfig(kind="ray", ray_address="10.0.0.5")
    with pytest.raises(ValueError, match="collector.ray_num_cpus"):
        CollectorConfig(kind="ray", ray_num_cpus=0)
    with pytest.raises(ValueError, match="collector.ray_num_cpus"):
        CollectorConfig(kind="ray", ray_address="10.0.0.5:6379", ray_num_cpus=2)
    with pytest.raises(ValueError, match="collector.ray_address"):
        CollectorConfig(kind="multi", ray_address="10.0.0.5:6379")
    with pytest.raises(ValueError, match="'single', 'multi' or 'ray'"):
        CollectorConfig(kind="dask")


def test_package_imports_without_ray_and_names_the_extra():
    code = (
        "import sys; sys.modules['ray'] = None\n"  # `import ray` now fails as if Ray were not installed
        "import torchrl_ctfde.training, torchrl_ctfde.evaluation\n"
        "from torchrl_ctfde.ray_runtime import ensure_ray\n"
        "try:\n    ensure_ray(None, 2)\nexcept ImportError as err:\n    print('ERR', err)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "ERR" in res.stdout and '.[distributed]' in res.stdout, res.stdout


# ----------------------------------------------------------------------------- collector=ray
def test_collector_ray_smoke_run_through_hydra(local_ray, tmp_path):
    res = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "ctfde_mpc.py"), f"hydra.run.dir={tmp_path}", "experiment=smoke",
         "collector=ray", f"collector.ray_address={local_ray}", "collector.total_frames=240", "logger.plots=false"],
        capture_output=True, text=True, cwd=tmp_path, timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "eval success" in res.stdout, res.stdout
    run = tmp_path / "seed_0"
    assert _steps(run / "scalars" / "train" / "sigma.csv") == [80, 160, 240]
    assert _steps(run / "scalars" / "eval" / "return.csv")
    assert _steps(run / "scalars" / "loss" / "value.csv") == [160, 240]  # no update on the random first batch
    assert torch.load(run / CHECKPOINT, weights_only=False)["frames"] == 240


def test_killed_remote_collector_stops_with_checkpoint_rows_kept_then_resumes(local_ray, tmp_path, monkeypatch):
    """``ray.kill`` of one remote collector mid-run: the run stops with a clear message.

    RayCollector does not replace a dead remote collector (and ``ray.kill`` forbids a restart), so
    the next collection fails; the training loop writes its checkpoint at the last finished
    iteration, keeps every CSV row it logged and says how to resume; ``resume`` then completes the
    run on fresh workers without losing or repeating a row. The same run checks that the policy
    weights reach the workers after each update.
    """
    cfg = _smoke_cfg(["collector.total_frames=320", "logger.plots=false", "logger.eval_every=1"])
    seen = {}
    real_build = trainer_module.build_collector

    class KillSecondWorkerAfter:
        def __init__(self, inner, policy, batches):
            self.inner, self.policy, self.batches = inner, policy, batches

        def __iter__(self):
            for i, batch in enumerate(self.inner):
                yield batch
                if i + 1 == self.batches:  # the loop has updated and pushed the weights of this iteration
                    remote = ray.get(self.inner.remote_collectors[0].get_distant_attr.remote("policy"))
                    local = TensorDict.from_module(self.policy)
                    seen["weights_equal"] = bool((TensorDict.from_module(remote) == local).all())
                    seen["changed"] = not bool((local == seen["initial"]).all())
                    seen["sigma"] = (float(remote.module[1].sigma), float(self.policy.module[1].sigma))
                    ray.kill(self.inner.remote_collectors[1])

        def __getattr__(self, name):
            return getattr(self.inner, name)

    def build(cfg_run, env, policy, total_frames, seed):
        seen["initial"] = TensorDict.from_module(policy).clone()
        return KillSecondWorkerAfter(real_build(cfg_run, env, policy, total_frames, seed), policy, batches=3)

    monkeypatch.setattr(trainer_module, "build_collector", build)
    with pytest.raises(CollectorWorkerLost) as info:
        train(cfg, tmp_path)
    message = str(info.value)
    assert "remote collector 1 of 2 died" in message and "stopped at frame 240" in message, message
    assert f"resume with resume={tmp_path}" in message, message
    # the weights the workers fly are the learner's, updated (and the exploration noise annealed)
    assert seen["changed"], "the learner's policy did not change: nothing to push"
    assert seen["weights_equal"], "the workers' policy differs from the learner's after update_policy_weights_()"
    assert seen["sigma"][0] == pytest.approx(seen["sigma"][1]) and seen["sigma"][1] < cfg.exploration.sigma_init
    scalars = tmp_path / "scalars"  # every row logged before the loss is there; the checkpoint is the last iteration's
    assert _steps(scalars / "train" / "sigma.csv") == [80, 160, 240]
    assert _steps(scalars / "eval" / "return.csv") == [80, 160, 240]
    assert torch.load(tmp_path / CHECKPOINT, weights_only=False)["frames"] == 240
    monkeypatch.setattr(trainer_module, "build_collector", real_build)
    result = train(cfg, tmp_path)
    assert result["frames"] == 320
    assert _steps(scalars / "train" / "sigma.csv") == [80, 160, 240, 320]
    assert _steps(scalars / "loss" / "value.csv") == [160, 240, 320]


def _ray_daemons() -> set:
    out = subprocess.run(["ps", "-eo", "pid=,comm="], capture_output=True, text=True).stdout.split("\n")
    return {int(line.split()[0]) for line in out if line.split()[1:] in (["gcs_server"], ["raylet"])}


@pytest.mark.slow  # a run on its own local Ray, about a minute: python -m pytest -m slow test/test_distributed.py
def test_sigterm_stops_a_collector_ray_run_cleanly_and_ends_its_local_ray(tmp_path):
    before = _ray_daemons()
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "examples" / "ctfde_mpc.py"), f"hydra.run.dir={tmp_path}", "experiment=smoke",
         "collector=ray", "collector.ray_num_cpus=2", "collector.total_frames=80000", "logger.plots=false"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
    )
    sigma = tmp_path / "seed_0" / "scalars" / "train" / "sigma.csv"
    deadline = time.monotonic() + 300
    while not (sigma.exists() and len(_steps(sigma)) >= 2):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.5)
    assert _ray_daemons() - before, "the run did not start a local Ray of its own"
    proc.terminate()
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert "stopped by SIGTERM at frame" in err, err[-3000:]
    frames = torch.load(tmp_path / "seed_0" / CHECKPOINT, weights_only=False)["frames"]
    assert _steps(sigma)[-1] == frames
    time.sleep(2)
    assert not (_ray_daemons() - before), "the run's local Ray outlived it"


def test_bad_ray_address_fails_within_30s_naming_the_key(tmp_path):
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "ctfde_mpc.py"), f"hydra.run.dir={tmp_path}", "experiment=smoke",
         "collector=ray", f"collector.ray_address=127.0.0.1:{_free_port()}"],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
    )
    elapsed = time.perf_counter() - t0
    assert res.returncode != 0
    assert "collector.ray_address" in res.stderr + res.stdout, (res.stderr + res.stdout)[-2000:]
    assert not (tmp_path / "seed_0" / CHECKPOINT).exists()
    assert elapsed < 30, f"took {elapsed:.0f} s"


def test_ray_address_that_never_answers_fails_within_the_timeout():
    """A port that accepts connections but is no Ray head: ``ray.init`` alone would wait for minutes."""
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    accepted = []
    stop = threading.Event()

    def serve():  # accept, never answer
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                accepted.append(server.accept()[0])
            except OSError:
                continue

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    code = (
        "import time\nfrom torchrl_ctfde.ray_runtime import connect_ray\nt0 = time.perf_counter()\n"
        f"try:\n    connect_ray('127.0.0.1:{port}', timeout=5, key='collector.ray_address')\n"
        "except ConnectionError as err:\n    print('ERR', round(time.perf_counter() - t0), err)\n"
    )
    try:
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    finally:
        stop.set()
        thread.join()
        for conn in accepted:
            conn.close()
        server.close()
    assert res.stdout.startswith("ERR"), (res.stdout + res.stderr)[-2000:]
    assert "collector.ray_address='127.0.0.1:" in res.stdout and "within 5 s" in res.stdout, res.stdout
    assert int(res.stdout.split()[1]) <= 10, res.stdout


# ----------------------------------------------------------------------------- the tables' runner
def _row_without_time(row):
    def norm(v):
        if isinstance(v, (int, float)):
            return "nan" if math.isnan(v) else float(v)
        return v

    return {k: norm(v) for k, v in row.items() if k != "time"}


def test_ray_table_backend_equals_serial_on_four_instances(local_ray, tmp_path):
    specs = make_instances(4, n_uavs=4, change_interval=5, base_seed=3000, max_steps=60)
    methods = [(FixedIFDSPolicy(), "IFDS (fixed)"), (ORCAPlanner(), "ORCA-3D")]
    checkpoint = ROOT / "checkpoints" / "ctfde_mpc.pt"
    if checkpoint.is_file():
        from torchrl_ctfde.evaluation import load_actor_checkpoint

        methods.append((load_actor_checkpoint(checkpoint, name="CTFDE-MPC"), "CTFDE-MPC"))
    tasks = [EvaluationTask(m, s, name) for m, name in methods for s in specs]
    serial = evaluate_tasks(tasks)
    log = RowLog(tmp_path / "rows.csv", ROW_FIELDS)
    order = []

    def on_row(i, row):
        order.append(i)
        log.append(row)

    remote = evaluate_tasks(tasks, backend="ray", on_row=on_row)
    assert sorted(order) == list(range(len(tasks)))
    assert all(r["error"] == "" for r in serial), [r["error"] for r in serial]
    assert [_row_without_time(r) for r in remote] == [_row_without_time(r) for r in serial]
    assert len({r["return"] for r in serial}) > len(methods)  # the instances differ: a real comparison
    streamed = {(r["method"], int(r["seed"])): float(r["return"]) for r in csv.DictReader(open(tmp_path / "rows.csv"))}
    assert streamed == {(r["method"], r["seed"]): pytest.approx(r["return"]) for r in serial}


def test_interrupted_row_log_keeps_its_rows_and_resumes_the_rest(tmp_path):
    """A table's rows streamed to a RowLog survive a kill mid-line; resuming flies only the missing ones."""
    from torchrl_ctfde.evaluation import PolicyMethod

    specs = make_instances(3, n_uavs=6, change_interval=5, base_seed=1000, max_steps=30)
    tasks = [EvaluationTask(PolicyMethod(FixedIFDSPolicy(), mode="ctfde"), s, "IFDS (fixed)") for s in specs]
    path = tmp_path / "rows.csv"
    log = RowLog(path, ROW_FIELDS)
    evaluate_tasks(tasks, on_row=lambda i, row: log.append(row))
    full = path.read_text().splitlines()
    assert len(full) == 4  # header + 3 rows
    path.write_text("\n".join(full[:3]) + "\n" + full[3][:10])  # two rows on disk, the third cut short
    log = RowLog(path, ROW_FIELDS, resume=True)
    todo = [t for t in tasks if t.key() not in log.done]
    assert [t.spec.seed for t in todo] == [1002]
    evaluate_tasks(todo, on_row=lambda i, row: log.append(row))
    log.finish([t.key() for t in tasks])
    again = path.read_text().splitlines()
    assert again[:3] == full[:3]  # the finished rows are kept as they were (their Ti. included)
    assert again[3].split(",")[:4] == full[3].split(",")[:4] and len(again) == 4
    with pytest.raises(ValueError, match="columns"):  # a file of other columns is not resumed into
        RowLog(path, ROW_FIELDS[:-1], resume=True)


def cfg_overrides(address):
    return ["algo=lookahead_distillation", "experiment=smoke", "distill.horizon=3", "distill.batch_size=64",
            "logger.plots=false", "distill.sizes=[4,6]", "collector=ray", f"collector.ray_address={address}",
            "collector.frames_per_batch=80"]


def test_dagger_rounds_fly_and_label_on_the_ray_collection(local_ray, tmp_path):
    cfg = load_train_config(*cfg_overrides(local_ray), "distill.rounds=2", "collector.num_workers=1")
    out = train(cfg, tmp_path, seed=0)
    state = torch.load(tmp_path / CHECKPOINT, weights_only=False)["components"]
    rows = state["buffer"]["filled"]
    assert out["iterations"] == 2 and state["round"] == 2
    assert out["frames"] == 2 * 2 * 80  # one batch of frames_per_batch per size and round
    assert 0 < rows.shape[0] <= 2 * 80 * (4 + 6) and rows["agents", "teacher_weight"].eq(1).all()
    assert rows["agents", "neighbour_set"].shape[1:] == (1, 4, 7)
    assert ray.is_initialized()  # the collectors joined the running Ray and left it running
    with pytest.raises(ValueError, match=r"collector.num_workers x len\(distill.sizes\)"):
        train(load_train_config(*cfg_overrides(local_ray), "collector.num_workers=2", "distill.rounds=3"), tmp_path, seed=0)
