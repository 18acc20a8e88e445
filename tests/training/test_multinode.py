"""Multi-node and SLURM on one machine, through Lightning's own cluster environments.

Real ``dvlo4d fit`` processes, one CPU rank per simulated node, rendezvous on the loopback
interface (gloo, ``GLOO_SOCKET_IFNAME=lo``):

* ``two_nodes``: two processes started with ``MASTER_ADDR``/``MASTER_PORT``/``NODE_RANK``/
  ``WORLD_SIZE`` (Lightning's ``LightningEnvironment``), 2 epochs, validation at the end;
* ``torchrun_nodes``: the same two nodes with the variables torchrun sets (``TorchElasticEnvironment``), one batch;
* ``slurm_job``: ``conf/slurm/train.sbatch`` itself under ``bash``, with a fake ``srun`` first on
  ``PATH`` that starts one task per slot with the variables srun sets (Lightning's
  ``SLURMEnvironment``) and a fake ``scontrol`` that records its arguments. Leg 1: both ranks
  pause after their first batch (:class:`tests.helpers.rank_probe.RankProbe`), get SIGUSR2 one by one,
  save, requeue and exit; leg 2: the same command again, as the requeued job runs it.

:mod:`tests.helpers.rank_probe` records what every rank saw. Every process runs under a wall-clock limit
(its whole session is killed past it) and every collective under ``DVLO4D_DDP_TIMEOUT_S``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
import pytest
import torch

from dvlo4d.config import load_config
from dvlo4d.data.datamodule import ClipDataModule, TrainClipDataset, sequence_ids
from dvlo4d.data.shards import ShardSet
from dvlo4d.training.lit import DVLO4DModule
from dvlo4d.training.train import csv_metrics_files
from tests.helpers.paths import REPO
from tests.helpers.tiny_runs import tiny_overrides

TINY = REPO / "conf" / "experiment" / "tiny.yaml"
SBATCH = REPO / "conf" / "slurm" / "train.sbatch"
BIN = Path(sys.executable).parent  # the venv's dvlo4d entry point lives beside its python
NODES = 2
LIMIT_S = 270  # wall-clock bound of each launch (the SLURM fixture launches twice)
# a module fixture's launches count toward the first test that uses it: room for two launches on
# a loaded machine (a quiet 2-core machine needs ~40 s for both)
pytestmark = [pytest.mark.slow, pytest.mark.timeout(2 * LIMIT_S + 60)]
VAL_SEQUENCES = ["01", "08"]  # as many validation sequences as ranks
JOB_NAME = "dvlo4d"

TRAIN = {  # what both runs train: 2 epochs of 3 batches per rank, nothing written mid-epoch
    "trainer.accelerator": "cpu",
    "trainer.max_epochs": 2,
    "trainer.deterministic": True,
    "trainer.checkpoint_every_n_steps": 0,
    "trainer.callbacks": "[tests.helpers.rank_probe:RankProbe]",
}

FAKE_SRUN = r"""#!/usr/bin/env bash
# fake srun: runs its command once per task of the allocation, with the variables srun sets
set -u
printf '%s\n' "$@" > "$FAKE_SLURM_DIR/srun.args"
env | grep -E '^(SLURM_|MASTER_|OMP_NUM_THREADS=)' | sort > "$FAKE_SLURM_DIR/srun.env"
[ "${FAKE_SRUN_DRY:-0}" = 1 ] && exit 0
n=$((SLURM_NNODES * SLURM_NTASKS_PER_NODE))
pids=()
for ((i = 0; i < n; i++)); do
  SLURM_NTASKS=$n SLURM_NPROCS=$n SLURM_PROCID=$i SLURM_LOCALID=$((i % SLURM_NTASKS_PER_NODE)) \
  SLURM_NODEID=$((i / SLURM_NTASKS_PER_NODE)) SLURM_STEP_ID=0 SLURMD_NODENAME=localhost \
    "$@" > "$FAKE_SLURM_DIR/task$i.log" 2>&1 &
  pids+=($!)
done
rc=0
for i in "${!pids[@]}"; do
  wait "${pids[$i]}"; r=$?
  echo "$r" > "$FAKE_SLURM_DIR/task$i.rc"
  [ "$r" -ne 0 ] && rc=$r
done
exit $rc
"""

FAKE_SCONTROL = r"""#!/usr/bin/env bash
# fake scontrol: records its arguments, one call per line
echo "$*" >> "$FAKE_SCONTROL_LOG"
"""


# ----------------------------------------------------------------------------- process helpers


def _port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port(low: int = 15000, high: int = 34999) -> int:
    """A free port in the range the sbatch script derives from job ids."""
    rng = random.Random(os.getpid() ^ time.time_ns())
    for _ in range(200):
        port = rng.randint(low, high)
        if _port_is_free(port):
            return port
    raise RuntimeError(f"no free port in {low}..{high}")


def _clean_env(**extra: str) -> dict[str, str]:
    """This process's environment without any cluster / rendezvous variable, plus ``extra``."""
    drop = (
        "SLURM_",
        "MASTER_",
        "TORCHELASTIC_",
        "PL_",
        "NODE_RANK",
        "GROUP_RANK",
        "LOCAL_RANK",
        "RANK",
        "WORLD_SIZE",
        "LOCAL_WORLD_SIZE",
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
    env.update(
        PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep),
        OMP_NUM_THREADS="1",
        DVLO4D_DDP_TIMEOUT_S="120",
        GLOO_SOCKET_IFNAME="lo",
        CUDA_VISIBLE_DEVICES="",
        PYTHONFAULTHANDLER="1",
        PATH=os.pathsep.join([str(BIN), env.get("PATH", "")]),
    )
    env.update(extra)
    return env


def _start(cmd: list[str], env: dict[str, str], log: Path, cwd: Path = REPO) -> subprocess.Popen:
    """``cmd`` in its own session (so that a timeout can kill it with all its children)."""
    with open(log, "wb") as out:
        return subprocess.Popen(cmd, env=env, cwd=cwd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def _tails(logs: list[Path]) -> str:
    return "\n".join(f"--- {p}:\n{p.read_text(errors='replace')[-3000:]}" for p in logs if p.is_file())


def _kill(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)  # the session this test started for it
            except ProcessLookupError:
                pass
            p.wait()


def _finish(procs: list[subprocess.Popen], logs: list[Path], deadline: float) -> list[int]:
    """Exit codes of ``procs``; past ``deadline`` (monotonic) everything is killed and the test fails."""
    try:
        return [p.wait(timeout=max(1.0, deadline - time.monotonic())) for p in procs]
    except subprocess.TimeoutExpired:
        _kill(procs)
        pytest.fail(f"multi-node run exceeded {LIMIT_S} s and was killed\n{_tails(logs)}")
    except BaseException:  # pytest-timeout, Ctrl-C: leave no rank behind
        _kill(procs)
        raise


def _probe(probe_dir: Path) -> dict[int, dict]:
    records = {}
    for r in range(NODES):
        path = probe_dir / f"rank{r}.json"
        assert path.is_file(), f"rank {r} recorded nothing in {probe_dir}"
        records[r] = json.loads(path.read_text())
    return records


def _overrides(extra: dict[str, object]) -> list[str]:
    return [f"{k}={v}" for k, v in extra.items()]


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def multinode_data(tiny_world, tmp_path_factory) -> dict[str, Path]:
    """``tiny_world`` plus validation shards with two sequences (one per rank)."""
    from dvlo4d.data.shards import WriteConfig, write_shards

    val = tmp_path_factory.mktemp("val2") / "shards"
    write_shards(
        WriteConfig(root=str(tiny_world["kitti"]), sequences=VAL_SEQUENCES, out=str(val), clip_len=4, kind="sequences"),
        progress=False,
    )
    return {**tiny_world, "val": val}


def _data_overrides(world: dict[str, Path], run_root: Path, **extra: object) -> dict[str, object]:
    """tiny_overrides as a dict, validating on ``VAL_SEQUENCES``."""
    pairs = (o.split("=", 1) for o in tiny_overrides(world, run_root, **extra))
    out: dict[str, object] = dict(pairs)
    out["data.val_sequences"] = "[" + ",".join(VAL_SEQUENCES) + "]"
    return out


@pytest.fixture(scope="module")
def two_nodes(multinode_data, tmp_path_factory) -> dict:
    """Two ``dvlo4d fit`` processes, "nodes" 0 and 1, joined through the plain environment."""
    root = tmp_path_factory.mktemp("two_nodes")
    probe, port = root / "probe", free_port()
    overrides = _data_overrides(
        multinode_data,
        root / "runs",
        **TRAIN,
        **{
            "run.name": "nodes",
            "trainer.strategy": "ddp",
            "trainer.num_nodes": NODES,
            "trainer.devices": 1,
            "trainer.check_val_every_n_epoch": 2,
        },
    )
    cmd = [str(BIN / "dvlo4d"), "fit", "--config", str(TINY), *_overrides(overrides)]
    logs = [root / f"node{n}.log" for n in range(NODES)]
    deadline = time.monotonic() + LIMIT_S
    procs = [
        _start(
            cmd,
            _clean_env(
                MASTER_ADDR="127.0.0.1",
                MASTER_PORT=str(port),
                NODE_RANK=str(n),
                WORLD_SIZE=str(NODES),
                DVLO4D_PROBE_DIR=str(probe),
            ),
            logs[n],
        )
        for n in range(NODES)
    ]
    codes = _finish(procs, logs, deadline)
    assert codes == [0] * NODES, _tails(logs)
    return {
        "port": port,
        "ranks": _probe(probe),
        "run_dir": root / "runs" / "nodes",
        "overrides": overrides,
        "logs": logs,
    }


@pytest.fixture(scope="module")
def torchrun_nodes(multinode_data, tmp_path_factory) -> dict:
    """The same two nodes started with the variables ``torchrun --nnodes=2 --nproc-per-node=1``
    gives its workers (Lightning's ``TorchElasticEnvironment``), one batch each. torchrun itself
    is not run: its workers leave the agent's session, so a hung run could not be bounded."""
    root = tmp_path_factory.mktemp("torchrun")
    probe, port = root / "probe", free_port()
    overrides = _data_overrides(
        multinode_data,
        root / "runs",
        **{
            **TRAIN,
            "run.name": "torchrun",
            "trainer.strategy": "ddp",
            "trainer.num_nodes": NODES,
            "trainer.devices": 1,
            "trainer.max_epochs": 1,
            "trainer.limit_train_batches": 1,
            "trainer.check_val_every_n_epoch": 100,
        },
    )
    cmd = [sys.executable, "-m", "dvlo4d.cli", "fit", "--config", str(TINY), *_overrides(overrides)]
    logs = [root / f"node{n}.log" for n in range(NODES)]
    deadline = time.monotonic() + LIMIT_S
    procs = [
        _start(
            cmd,
            _clean_env(
                MASTER_ADDR="127.0.0.1",
                MASTER_PORT=str(port),
                RANK=str(n),
                LOCAL_RANK="0",
                GROUP_RANK=str(n),
                ROLE_RANK=str(n),
                WORLD_SIZE=str(NODES),
                LOCAL_WORLD_SIZE="1",
                ROLE_WORLD_SIZE=str(NODES),
                TORCHELASTIC_RUN_ID="test",
                DVLO4D_PROBE_DIR=str(probe),
            ),
            logs[n],
        )
        for n in range(NODES)
    ]
    codes = _finish(procs, logs, deadline)
    assert codes == [0] * NODES, _tails(logs)
    return {"port": port, "ranks": _probe(probe), "run_dir": root / "runs" / "torchrun"}


@pytest.fixture(scope="module")
def slurm_job(multinode_data, tmp_path_factory) -> dict:
    """``bash conf/slurm/train.sbatch`` twice in one simulated 2-node allocation (see the module
    docstring): leg 1 is pre-empted by SIGUSR2 after the first batch, leg 2 is the requeued job."""
    root = tmp_path_factory.mktemp("slurm")
    fake = root / "bin"
    fake.mkdir()
    for name, text in (("srun", FAKE_SRUN), ("scontrol", FAKE_SCONTROL)):
        (fake / name).write_text(text)
        (fake / name).chmod(0o755)
    port = free_port()
    job_id = 20000 * 321 + (port - 15000)  # the script derives MASTER_PORT = 15000 + id % 20000
    overrides = _data_overrides(multinode_data, root / "runs", **TRAIN, **{"trainer.check_val_every_n_epoch": 100})
    for key in ("run.name", "data.num_workers"):  # the script's own
        overrides.pop(key, None)
    cmd = ["bash", str(SBATCH), str(TINY), *_overrides(overrides)]
    allocation = {  # what sbatch sets for `--nodes=2 --ntasks-per-node=1 --cpus-per-task=1`
        "SLURM_JOB_ID": str(job_id),
        "SLURM_JOBID": str(job_id),
        "SLURM_JOB_NAME": JOB_NAME,
        "SLURM_NNODES": str(NODES),
        "SLURM_JOB_NUM_NODES": str(NODES),
        "SLURM_NTASKS": str(NODES),
        "SLURM_NTASKS_PER_NODE": "1",
        "SLURM_CPUS_PER_TASK": "1",
        "SLURM_NODELIST": "localhost",
        "SLURM_JOB_NODELIST": "localhost",
        "FAKE_SCONTROL_LOG": str(root / "scontrol.calls"),
    }
    legs = []
    for leg in (1, 2):
        slurm_dir, probe = root / f"leg{leg}", root / f"leg{leg}" / "probe"
        slurm_dir.mkdir()
        env = _clean_env(
            **allocation,
            FAKE_SLURM_DIR=str(slurm_dir),
            DVLO4D_PROBE_DIR=str(probe),
            DVLO4D_PROBE_PAUSE_AT="1" if leg == 1 else "0",
        )
        env["PATH"] = os.pathsep.join([str(fake), env["PATH"]])
        logs = [slurm_dir / "sbatch.log", *(slurm_dir / f"task{i}.log" for i in range(NODES))]
        deadline = time.monotonic() + LIMIT_S
        job = _start(cmd, env, logs[0])
        signalled = []
        if leg == 1:
            paused = [probe / f"paused{r}" for r in range(NODES)]
            try:
                while not all(p.is_file() and p.read_text() for p in paused):
                    if job.poll() is not None or time.monotonic() > deadline:
                        pytest.fail(f"the ranks never paused after their first batch\n{_tails(logs)}")
                    time.sleep(0.05)
                for p in paused:  # SLURM signals every task; here one by one
                    signalled.append(int(p.read_text()))
                    os.kill(signalled[-1], signal.SIGUSR2)
                (probe / "release").write_text("")
            except BaseException:
                _kill([job])
                raise
        [code] = _finish([job], logs, deadline)
        task_codes = [int((slurm_dir / f"task{i}.rc").read_text()) for i in range(NODES)]
        calls = (root / "scontrol.calls").read_text().splitlines() if (root / "scontrol.calls").is_file() else []
        legs.append(
            {
                "code": code,
                "task_codes": task_codes,
                "ranks": _probe(probe),
                "signalled": signalled,
                "scontrol": calls,
                "dir": slurm_dir,
                "logs": logs,
                "last": torch.load(root / "runs" / JOB_NAME / "checkpoints" / "last.ckpt", weights_only=False),
            }
        )
    return {
        "job_id": job_id,
        "port": port,
        "legs": legs,
        "root": root,
        "overrides": overrides,
        "run_dir": root / "runs" / JOB_NAME,
    }


# ----------------------------------------------------------------------------- 1. two simulated nodes


def test_two_env_nodes_join_one_world_through_lightning_environment(two_nodes):
    ranks = two_nodes["ranks"]
    for r, rec in ranks.items():
        info = rec["info"]
        assert info["environment"] == "LightningEnvironment"
        # one rank per node: global rank = NODE_RANK, local rank 0, world size = WORLD_SIZE
        assert (info["global_rank"], info["node_rank"], info["local_rank"]) == (r, r, 0)
        assert (info["world_size"], info["num_nodes"], info["devices_per_node"]) == (NODES, NODES, 1)
        assert (info["main_address"], info["main_port"]) == ("127.0.0.1", two_nodes["port"])
        assert info["default_root_dir"] == str(two_nodes["run_dir"].resolve())
        assert rec["finished"]
    assert ranks[0]["info"]["pid"] != ranks[1]["info"]["pid"]


def test_two_nodes_see_disjoint_clips_and_equal_batch_counts(two_nodes, multinode_data):
    ranks = two_nodes["ranks"]
    shards = ShardSet(multinode_data["train"])
    clips = shards.clips_of(sequence_ids(["00", "01"]))
    assert len(clips) == 12  # 2 sequences x 6 clips of 4 pairs: 3 batches of 2 per rank and epoch
    for epoch in (0, 1):
        seen = {r: [b["keys"] for b in rec["batches"] if b["epoch"] == epoch] for r, rec in ranks.items()}
        assert [len(seen[r]) for r in range(NODES)] == [3, 3]
        flat = {r: [k for batch in seen[r] for k in batch] for r in seen}
        assert not set(flat[0]) & set(flat[1])
        assert sorted(flat[0] + flat[1]) == sorted(c.key for c in clips)
        for r in range(NODES):  # exactly the rank's share of the epoch's global order
            ds = TrainClipDataset(
                shards.read_clip, clips, transform=None, batch_size=2, sub_clip_len=2, seed=42, rank=r, world_size=NODES
            )
            assert seen[r] == ds.batch_keys(epoch)
    # every step's logged loss is the mean over the two nodes' own losses: gradients were shared
    local = [[b["local_loss"] for b in ranks[r]["batches"]] for r in range(NODES)]
    for r in range(NODES):
        logged = [b["logged_step_loss"] for b in ranks[r]["batches"]]
        assert logged == pytest.approx([(a + b) / 2 for a, b in zip(*local)], abs=1e-5)
    assert max(abs(a - b) for a, b in zip(*local)) > 1e-4  # the nodes did train on different clips
    assert [b["global_step"] for b in ranks[0]["batches"]] == [b["global_step"] for b in ranks[1]["batches"]]


def test_only_global_rank_zero_writes_checkpoints(two_nodes):
    ranks, ckpt_dir = two_nodes["ranks"], two_nodes["run_dir"] / "checkpoints"
    saves = {r: [(Path(s["path"]).name, s["global_step"]) for s in rec["saves"]] for r, rec in ranks.items()}
    assert saves[0] == saves[1] and saves[0]  # every rank takes part in every save ...
    assert ("last.ckpt", 12) in saves[0]
    assert ranks[1]["writes"] == []  # ... and only global rank 0 writes
    written = {Path(w["path"]).name for w in ranks[0]["writes"]}
    assert {p.name for p in ckpt_dir.iterdir()} == written  # no temporaries, no per-rank copies
    ckpt = torch.load(ckpt_dir / "last.ckpt", weights_only=False)
    assert ckpt["global_step"] == 12 and ckpt["hyper_parameters"]["config"]["trainer"]["num_nodes"] == NODES


def _same(a: float | None, b: float | None) -> bool:
    if a is None or b is None or math.isnan(a) or math.isnan(b):
        return (a is None or math.isnan(a)) and (b is None or math.isnan(b))
    return abs(a - b) <= 1e-6 * max(1.0, abs(b))


def test_two_node_validation_equals_the_single_process_run(two_nodes, multinode_data):
    ranks, run_dir = two_nodes["ranks"], two_nodes["run_dir"]
    [val0], [val1] = ranks[0]["val"], ranks[1]["val"]
    assert val0["epoch"] == val1["epoch"] == 1
    # each node validated one of the two sequences; both hold the metric of both
    assert {k for k in val0["metrics"] if k.startswith("val/rpe_t/")} == {f"val/rpe_t/{s}" for s in VAL_SEQUENCES}
    assert val0["metrics"] == val1["metrics"]
    with open(csv_metrics_files(run_dir)[-1]) as f:
        logged = [row for row in csv.DictReader(f) if row.get("val/rpe_t/08")]
    assert len(logged) == 1
    # one process validating both sequences with the checkpoint the two nodes validated
    cfg = load_config(TINY, _overrides(two_nodes["overrides"]))
    module = DVLO4DModule.load_from_checkpoint(
        str(run_dir / "checkpoints" / "last.ckpt"), map_location="cpu", weights_only=True
    )
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        enable_checkpointing=False,
    )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the nodes ran (trainer.cpu_threads=1); many small ops
    try:
        [single] = trainer.validate(module, datamodule=ClipDataModule(cfg.data, seed=cfg.run.seed), verbose=False)
    finally:
        torch.set_num_threads(threads)
    single = {k: v for k, v in single.items() if k.startswith("val/")}  # ("step" is logged beside them)
    assert set(single) == set(val0["metrics"])
    for key, value in single.items():
        assert _same(val0["metrics"][key], float(value)), (key, val0["metrics"][key], float(value))
        assert _same(float(logged[0][key]) if logged[0][key] else None, float(value)), key
    assert all(math.isfinite(float(single[f"val/rpe_t/{s}"])) for s in VAL_SEQUENCES)


def test_torchrun_style_nodes_use_torchelastic_environment(torchrun_nodes, multinode_data):
    ranks = torchrun_nodes["ranks"]
    for r, rec in ranks.items():
        info = rec["info"]
        assert info["environment"] == "TorchElasticEnvironment"
        assert (info["global_rank"], info["node_rank"], info["local_rank"], info["world_size"]) == (r, r, 0, NODES)
        assert (info["main_address"], info["main_port"]) == ("127.0.0.1", torchrun_nodes["port"])
        assert info["default_root_dir"] == str(torchrun_nodes["run_dir"].resolve()) and rec["finished"]
    [k0], [k1] = ([b["keys"] for b in ranks[r]["batches"]] for r in range(NODES))
    assert len(k0) == len(k1) == 2 and not set(k0) & set(k1)
    assert ranks[1]["writes"] == [] and ranks[0]["writes"]


# ----------------------------------------------------------------------------- 2. a simulated SLURM allocation


def _environment_of(monkeypatch, tmp_path, env: dict[str, str]) -> object:
    from lightning.pytorch.utilities.rank_zero import rank_zero_only

    # building a Trainer as global rank 1 sets Lightning's process-wide rank_zero_only.rank, which
    # would silence every later logger of this pytest process: restore it after the test
    monkeypatch.setattr(rank_zero_only, "rank", getattr(rank_zero_only, "rank", 0))
    for key in list(os.environ):
        if key not in _clean_env():
            monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    from dvlo4d.training.train import build_trainer

    cfg = load_config(
        TINY,
        [
            f"run.root={tmp_path}",
            "trainer.strategy=ddp",
            f"trainer.num_nodes={NODES}",
            "trainer.devices=1",
            "trainer.enable_progress_bar=false",
        ],
    )
    return build_trainer(cfg).strategy.cluster_environment


def test_trainer_callbacks_by_import_path():
    from lightning.pytorch.callbacks import LearningRateMonitor

    from dvlo4d.errors import ConfigError
    from dvlo4d.training.train import import_callbacks

    [monitor] = import_callbacks(["lightning.pytorch.callbacks:LearningRateMonitor"])
    assert isinstance(monitor, LearningRateMonitor)
    for bad, why in (
        ("lightning.pytorch.callbacks.LearningRateMonitor", "not of the form"),
        ("dvlo4d.no_such_module:X", "cannot import"),
        ("dvlo4d.training.train:NoSuchClass", "cannot import"),
        ("dvlo4d.training.train:fit", "not a lightning Callback class"),
    ):
        with pytest.raises(ConfigError, match=why) as info:
            import_callbacks([bad])
        assert bad in str(info.value) and "trainer.callbacks" in str(info.value)


SRUN_TASK = {
    "SLURM_NTASKS": "2",
    "SLURM_NTASKS_PER_NODE": "1",
    "SLURM_NNODES": "2",
    "SLURM_PROCID": "1",
    "SLURM_LOCALID": "0",
    "SLURM_NODEID": "1",
    "SLURM_JOB_ID": "77",
    "SLURM_NODELIST": "localhost",
}


def test_cluster_environment_choice(monkeypatch, tmp_path):
    """srun -> SLURM (without Lightning's own requeue: ours saves first); torchrun inside an
    allocation (``srun torchrun``) -> TorchElastic, whose RANK numbers the ranks (SLURM_PROCID
    numbers the torchrun agents there); plain variables -> Lightning's own."""
    from lightning.pytorch.plugins.environments import LightningEnvironment, SLURMEnvironment, TorchElasticEnvironment

    slurm = _environment_of(monkeypatch, tmp_path, SRUN_TASK)
    assert isinstance(slurm, SLURMEnvironment) and not slurm.auto_requeue
    assert (slurm.global_rank(), slurm.world_size(), slurm.node_rank()) == (1, 2, 1)
    elastic = _environment_of(
        monkeypatch,
        tmp_path,
        {
            **SRUN_TASK,
            "SLURM_NTASKS": "2",
            "TORCHELASTIC_RUN_ID": "x",
            "RANK": "0",
            "LOCAL_RANK": "0",
            "GROUP_RANK": "0",
            "LOCAL_WORLD_SIZE": "1",
            "WORLD_SIZE": "2",
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": "29500",
        },
    )
    assert isinstance(elastic, TorchElasticEnvironment) and elastic.global_rank() == 0
    plain = _environment_of(
        monkeypatch, tmp_path, {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500", "NODE_RANK": "1", "WORLD_SIZE": "2"}
    )
    assert isinstance(plain, LightningEnvironment) and plain.node_rank() == 1


def test_slurm_allocation_gives_ranks_world_and_run_dir_as_on_a_cluster(slurm_job):
    job_id = slurm_job["job_id"]
    for leg in slurm_job["legs"]:
        for r, rec in leg["ranks"].items():
            info = rec["info"]
            assert info["environment"] == "SLURMEnvironment"
            # SLURM_PROCID / SLURM_NODEID / SLURM_LOCALID / SLURM_NTASKS from the fake srun
            assert (info["global_rank"], info["node_rank"], info["local_rank"]) == (r, r, 0)
            assert (info["world_size"], info["num_nodes"], info["devices_per_node"]) == (NODES, NODES, 1)
            # rank 0's host from SLURM_NODELIST, the port the script derived from the job id
            assert info["main_address"] == "localhost"
            assert info["main_port"] == slurm_job["port"] == 15000 + job_id % 20000
            # the run directory is the job's name: the requeued (or resubmitted) job finds it again
            assert info["default_root_dir"] == str(slurm_job["run_dir"].resolve())
            assert slurm_job["run_dir"].name == JOB_NAME


# ----------------------------------------------------------------------------- 4. the sbatch script itself


def _srun_args(slurm_dir: Path) -> list[str]:
    return (slurm_dir / "srun.args").read_text().splitlines()


def test_sbatch_script_hands_the_allocation_to_dvlo4d(slurm_job):
    job_id = slurm_job["job_id"]
    for leg in slurm_job["legs"]:
        args = _srun_args(leg["dir"])
        assert args[:4] == ["dvlo4d", "fit", "--config", str(TINY)]
        for expected in (
            f"run.name={JOB_NAME}",
            "run.ckpt_path=last",
            "trainer.strategy=ddp",
            f"trainer.num_nodes={NODES}",
            "trainer.devices=1",
            "data.num_workers=0",
        ):
            assert expected in args, (expected, args)
        env = dict(line.split("=", 1) for line in (leg["dir"] / "srun.env").read_text().splitlines())
        assert env["MASTER_PORT"] == str(15000 + job_id % 20000) and env["OMP_NUM_THREADS"] == "1"
    stored = load_config(slurm_job["run_dir"] / "config.yaml")
    assert (stored.trainer.num_nodes, stored.trainer.devices, stored.data.num_workers) == (NODES, 1, 0)
    assert stored.run.name == JOB_NAME and stored.trainer.strategy == "ddp"


@pytest.mark.parametrize(
    "allocation, expected",
    [
        (
            {"SLURM_NNODES": "3", "SLURM_NTASKS_PER_NODE": "4", "SLURM_CPUS_PER_TASK": "8"},
            {
                "trainer.num_nodes=3",
                "trainer.devices=4",
                "data.num_workers=7",
                "MASTER_PORT=17345",
                "OMP_NUM_THREADS=8",
            },
        ),
        (
            {"SLURM_NNODES": "1", "SLURM_NTASKS_PER_NODE": "2", "MASTER_PORT": "29500"},  # no --cpus-per-task
            {
                "trainer.num_nodes=1",
                "trainer.devices=2",
                "data.num_workers=7",
                "MASTER_PORT=29500",
                "OMP_NUM_THREADS=8",
            },
        ),
    ],
)
def test_sbatch_script_variable_handling(tmp_path, allocation, expected):
    """The script's arithmetic for other allocations (a fake srun that only records)."""
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "srun").write_text(FAKE_SRUN)
    (fake / "srun").chmod(0o755)
    env = _clean_env(
        SLURM_JOB_ID="4242345", SLURM_JOB_NAME="exp", FAKE_SLURM_DIR=str(tmp_path), FAKE_SRUN_DRY="1", **allocation
    )
    env["PATH"] = os.pathsep.join([str(fake), env["PATH"]])
    res = subprocess.run(
        ["bash", str(SBATCH), str(TINY), "optim.lr=0.002"],
        env=env,
        cwd=REPO,
        timeout=60,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    args = _srun_args(tmp_path)
    assert args[:4] == ["dvlo4d", "fit", "--config", str(TINY)] and args[-1] == "optim.lr=0.002"
    assert "run.name=exp" in args and "run.ckpt_path=last" in args
    recorded = set(args) | set((tmp_path / "srun.env").read_text().splitlines())
    assert expected <= recorded, expected - recorded


# ----------------------------------------------------------------------------- 3. the requeue loop


def test_sigusr2_saves_once_requeues_and_exits_zero(slurm_job):
    job_id, [first, second] = slurm_job["job_id"], slurm_job["legs"]
    assert first["code"] == 0 and first["task_codes"] == [0] * NODES, _tails(first["logs"])
    assert sorted(first["signalled"]) == sorted(rec["info"]["pid"] for rec in first["ranks"].values())
    for rec in first["ranks"].values():
        # paused after batch 1 with the signal pending; the flag is reduced at the end of batch 2
        assert len(rec["batches"]) == 2 and rec["finished"]
        assert [(Path(s["path"]).name, s["global_step"]) for s in rec["saves"]] == [("last.ckpt", 4)]
    assert [(Path(w["path"]).name, w["global_step"]) for w in first["ranks"][0]["writes"]] == [("last.ckpt", 4)]
    assert first["ranks"][1]["writes"] == []
    # mid-epoch: 2 of the epoch's 3 batches done
    loop = first["last"]["loops"]["fit_loop"]
    assert first["last"]["global_step"] == 4 and first["last"]["epoch"] == 0
    assert loop["epoch_loop.batch_progress"]["current"]["processed"] == 2
    assert loop["state_dict"]["combined_loader"] == [{"epoch": 0, "batches_done": 2}]
    # rank 0 asked SLURM to requeue this job, once; the requeued job ends normally without asking
    assert first["scontrol"] == [f"requeue {job_id}"]
    assert second["code"] == 0 and second["task_codes"] == [0] * NODES, _tails(second["logs"])
    assert second["scontrol"] == [f"requeue {job_id}"]


def _tensors(obj) -> list[torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, dict):
        return [t for k in sorted(obj, key=str) for t in _tensors(obj[k])]
    if isinstance(obj, (list, tuple)):
        return [t for v in obj for t in _tensors(v)]
    return []


def test_requeued_job_resumes_exactly_as_an_uninterrupted_run(slurm_job, two_nodes):
    [first, second], straight = slurm_job["legs"], two_nodes["ranks"]
    for r in range(NODES):
        legs = first["ranks"][r]["batches"] + second["ranks"][r]["batches"]
        ref = straight[r]["batches"]
        assert len(second["ranks"][r]["batches"]) == 4  # the rest of epoch 0, then epoch 1
        assert [b["keys"] for b in legs] == [b["keys"] for b in ref]  # the data position continued
        assert [b["global_step"] for b in legs] == [b["global_step"] for b in ref]
        assert [b["local_loss"] for b in legs] == pytest.approx([b["local_loss"] for b in ref], abs=1e-6)
    resumed = second["last"]
    reference = torch.load(two_nodes["run_dir"] / "checkpoints" / "last.ckpt", weights_only=False)
    assert resumed["global_step"] == reference["global_step"] == 12
    assert resumed["state_dict"].keys() == reference["state_dict"].keys()
    for k, v in reference["state_dict"].items():
        assert torch.allclose(resumed["state_dict"][k], v, rtol=0, atol=1e-6), k
    opt_a, opt_b = _tensors(resumed["optimizer_states"]), _tensors(reference["optimizer_states"])
    assert len(opt_a) == len(opt_b) > 0
    assert all(torch.allclose(a, b, rtol=0, atol=1e-6) for a, b in zip(opt_a, opt_b))
    steps = [g["step"] for g in resumed["optimizer_states"][0]["state"].values()]
    assert steps and all(float(s) == 12 for s in steps)  # Adam's own step counters continued too


def test_a_resubmitted_job_resumes_its_run_and_activates_its_environment(tmp_path):
    """The template named the run <job name>-<job id>, so a resubmit (a new job id,
    after an exit 2 or 74 as docs/FAULT_TOLERANCE.md says) started a fresh run silently. Two
    submissions of one job name now hand dvlo4d the same run and run.ckpt_path=last; RUN_NAME
    overrides it, and DVLO4D_ENV is activated first."""
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "srun").write_text(FAKE_SRUN)
    (fake / "srun").chmod(0o755)
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "activate").write_text(f'echo activated >> "{tmp_path}/activations"\n')
    names = []
    for job_id, extra in (("111", {}), ("222", {}), ("333", {"RUN_NAME": "other"})):
        allocation = {"SLURM_NNODES": "1", "SLURM_NTASKS_PER_NODE": "1", "SLURM_CPUS_PER_TASK": "1"}
        env = _clean_env(
            SLURM_JOB_ID=job_id,
            SLURM_JOB_NAME="solver",
            FAKE_SLURM_DIR=str(tmp_path),
            FAKE_SRUN_DRY="1",
            DVLO4D_ENV=str(venv),
            **allocation,
            **extra,
        )
        env["PATH"] = os.pathsep.join([str(fake), env["PATH"]])
        res = subprocess.run(["bash", str(SBATCH)], env=env, cwd=REPO, timeout=60, capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        args = _srun_args(tmp_path)
        assert args[:4] == ["dvlo4d", "fit", "--config", "conf/experiment/kitti_solver.yaml"]  # the recipe
        assert "run.ckpt_path=last" in args
        names.append(next(a for a in args if a.startswith("run.name=")))
    assert names == ["run.name=solver", "run.name=solver", "run.name=other"]
    assert (tmp_path / "activations").read_text().split() == ["activated"] * 3
