"""Remote outages: a loopback HTTP shard server that goes away and comes back.

An outage longer than the old retry budget (3 tries, 0.1 + 0.2 + 0.4 s) is waited out within
``data.remote_retry_window_s``; one longer than the window is a network failure, counted apart
from corrupt clips; a ``dvlo4d fit`` that meets it saves ``last.ckpt`` at that batch, exits 75
(the SLURM template's "requeue" status) and resumes from there once the server is back.
"""

from __future__ import annotations

import http.server
import re
import threading
import time
from pathlib import Path

import lightning as L
import pytest
import torch

from dvlo4d.cli import main as cli_main
from dvlo4d.data import remote as R
from dvlo4d.data.shards import ShardSet, WriteConfig, write_shards
from dvlo4d.errors import EXIT_REQUEUE, DataFormatError, RemoteUnavailableError
from tests.helpers.shard_server import (
    ALL_KEYS,
    B,
    module,
    run_epoch,
    world,  # noqa: F401 (the module fixture the tests take)
)
from tests.helpers.tiny_runs import TINY, tiny_overrides

CHUNK = 16 << 10  # bytes per write: a response in flight notices the outage between two


class OutageServer:
    """Files of ``root`` over HTTP on 127.0.0.1 (GET with Range, HEAD), on one port that stays
    the same when ``down()`` closes it (and cuts the responses in flight) and ``up()`` opens it."""

    def __init__(self, root: Path):
        self.root = root
        self.serving = threading.Event()
        self.trickle: tuple[int, float] | None = None  # (bytes per write, seconds between writes): a slow server
        self.port = 0
        self.up()

    def _handler(self) -> type[http.server.BaseHTTPRequestHandler]:
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def do_HEAD(self):
                self._serve(body=False)

            def do_GET(self):
                self._serve(body=True)

            def _serve(self, body: bool):
                path = server.root / self.path.lstrip("/")
                if not path.is_file():
                    self.send_error(404)
                    return
                data = path.read_bytes()
                m = re.match(r"bytes=(\d+)-(\d*)", self.headers.get("Range", ""))
                lo, hi = (int(m.group(1)), int(m.group(2) or len(data) - 1) + 1) if m else (0, len(data))
                self.send_response(206 if m else 200)
                self.send_header("Content-Length", str(hi - lo))
                self.end_headers()
                self.close_connection = True
                step, pause = server.trickle or (CHUNK, 0.0)
                for start in range(lo, hi if body else lo, step):
                    if not server.serving.is_set():
                        return  # the outage: the connection closes mid-body
                    self.wfile.write(data[start : min(start + step, hi)])
                    self.wfile.flush()
                    time.sleep(pause)

        return Handler

    def up(self) -> None:
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", self.port), self._handler())
        self.port = self.httpd.server_address[1]
        self.serving.set()
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def down(self) -> None:
        self.serving.clear()
        self.httpd.shutdown()
        self.httpd.server_close()  # connections to the port are refused from now on

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}/{path}"


@pytest.fixture
def waits(monkeypatch) -> list[float | None]:
    """Every answer of :meth:`Outage.failed` (a delay in seconds, or None: gave up)."""
    seen: list[float | None] = []
    failed = R.Outage.failed

    def spy(self):
        seen.append(failed(self))
        return seen[-1]

    monkeypatch.setattr(R.Outage, "failed", spy)
    return seen


@pytest.fixture
def server(world):
    """An :class:`OutageServer` of the streaming tests' shard sets, closed at the end."""
    s = OutageServer(world["root"])
    yield s
    if s.serving.is_set():
        s.down()


@pytest.mark.slow
def test_an_outage_longer_than_the_old_retries_is_waited_out(world, server, waits):
    dm = module(world, train_shards=server.url("train/"), remote_retries=3, remote_retry_window_s=60.0)
    clean = [b.keys for b in run_epoch(dm, 1)]
    server.down()
    back = threading.Timer(1.5, server.up)  # twice the old 0.7 s of backoff
    back.start()
    try:
        batches = run_epoch(dm, 1)
    finally:
        back.join()
    assert [b.keys for b in batches] == clean
    assert sum(b.read.corrupt_skipped for b in batches) == 0 and dm.corrupt_samples == 0
    assert not any(b.read.network_lost_keys for b in batches)
    assert None not in waits and sum(waits) >= 1.0  # waited past the old budget, never gave up


def test_an_outage_longer_than_the_window_is_a_network_failure_not_corruption(world, server, waits):
    dm = module(
        world, train_shards=server.url("train/"), remote_retries=1, remote_retry_window_s=0.5, max_corrupt_fraction=0.0
    )  # a single corrupt clip would stop the epoch
    dm.set_epoch(0)
    batches = iter(dm.train_dataloader())
    first = next(batches)
    server.down()
    rest = list(batches)
    assert len(rest) == len(ALL_KEYS) // B - 1  # the epoch keeps its length (slots filled with good clips)
    lost = [k for b in rest for k in b.read.network_lost_keys]
    assert lost and set(lost) <= set(ALL_KEYS) - set(first.keys)
    assert sum(b.read.corrupt_skipped for b in rest) == 0 and dm.corrupt_samples == 0
    error = next(b.read.network_error for b in rest if b.read.network_lost_keys)
    assert f"127.0.0.1:{server.port}/train/" in error and "network failure" in error and "Connection refused" in error
    assert waits.count(None) >= 1 and sum(w for w in waits if w) <= 0.5 + 1e-6  # one window, then one try per read


def test_setup_waits_for_an_unreachable_manifest_then_names_a_network_failure(server, waits):
    server.down()
    with pytest.raises(RemoteUnavailableError, match=r"manifest\.json: cannot read .*unreachable for") as info:
        R.RemoteShardSet(server.url("train/"), retries=2, timeout_s=2.0, retry_window_s=0.3)
    assert info.value.exit_status == EXIT_REQUEUE
    assert waits[-1] is None and len(waits) >= 3  # at least the retries, within the window


# ----------------------------------------------------------------------------- a fit that loses its server


@pytest.fixture(scope="module")
def one_clip_shards(tiny_world, tmp_path_factory) -> Path:
    """The tiny world's training clips, one clip per shard (each new shard is a new request)."""
    out = tmp_path_factory.mktemp("outage") / "train"
    write_shards(
        WriteConfig(root=str(tiny_world["kitti"]), sequences=["00", "01"], out=str(out), clip_len=4, shard_size=1),
        progress=False,
    )
    assert len({c.shard for c in ShardSet(out).clips}) == len(ShardSet(out).clips) >= 8
    return out


SERVER: OutageServer | None = None  # the server TakeServerDown takes down (a fit's callbacks are built by name)


class TakeServerDown(L.Callback):
    """``trainer.callbacks`` entry: the shard server goes away after the first training batch."""

    def on_train_batch_end(self, trainer, *args) -> None:
        if SERVER is not None and SERVER.serving.is_set():
            SERVER.down()


def _progress(ckpt: Path) -> tuple[int, int]:
    """(global step, finished epochs) of a checkpoint."""
    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    return int(state["global_step"]), int(state["loops"]["fit_loop"]["epoch_progress"]["current"]["completed"])


@pytest.mark.slow
def test_a_fit_that_loses_its_server_saves_last_ckpt_exits_75_and_resumes(
    tiny_world, one_clip_shards, tmp_path, capsys
):
    global SERVER
    SERVER = server = OutageServer(one_clip_shards.parent)
    over = tiny_overrides(
        tiny_world,
        tmp_path,
        **{
            "data.train_shards": server.url("train/"),
            "data.val_sequences": "[]",
            "data.num_workers": 0,
            "data.shuffle_buffer": 0,
            "data.remote_retries": 1,
            "data.remote_retry_window_s": 0.5,
            "trainer.checkpoint_every_n_steps": 0,
            "trainer.callbacks": "[tests.training.test_outages:TakeServerDown]",
            "run.name": "outage",
        },
    )
    last = tmp_path / "outage" / "checkpoints" / "last.ckpt"
    try:
        assert cli_main(["fit", "--config", str(TINY), *over]) == EXIT_REQUEUE
        err = capsys.readouterr().err
        assert "network failure" in err and "Exit status 75" in err and str(last) in err
        step, epochs = _progress(last)
        assert step > 0 and epochs == 0  # saved inside the epoch, at the batch that lost its clips
        server.up()
        SERVER = None
        assert cli_main(["fit", "--config", str(TINY), *over, "run.ckpt_path=last"]) == 0
    finally:
        SERVER = None
        if server.serving.is_set():
            server.down()
    resumed_step, epochs = _progress(last)
    assert epochs == 1 and resumed_step > step


# ----------------------------------------------------------------------------- a data error past the limit


@pytest.mark.slow
def test_corrupt_clips_past_the_limit_save_last_ckpt_first_and_exit_2(tiny_world, tmp_path, capsys):
    from dvlo4d.config import load_config
    from dvlo4d.data.datamodule import ClipDataModule
    from dvlo4d.errors import EXIT_ERROR
    from tests.helpers.shard_bytes import clip_member, copy_folder, flip_byte

    shards = copy_folder(tiny_world["train"], tmp_path / "train")
    over = tiny_overrides(
        tiny_world,
        tmp_path,
        **{
            "data.train_shards": shards,
            "data.max_corrupt_fraction": 0.0,
            "trainer.check_val_every_n_epoch": 100,
            "trainer.checkpoint_every_n_steps": 0,
            "run.name": "corrupt",
        },
    )
    cfg = load_config(TINY, over)
    dm = ClipDataModule(cfg.data, seed=cfg.run.seed, rank=0, world_size=1)
    dm.setup("fit")
    key = dm.train_dataset().batch_keys(0)[-1][0]  # a clip of the epoch's last batch
    path, offset, size = clip_member(ShardSet(shards), key, "001.bin")
    flip_byte(path, offset + size // 2)
    assert cli_main(["fit", "--config", str(TINY), *over]) == EXIT_ERROR
    assert "data.max_corrupt_fraction" in capsys.readouterr().err
    step, epochs = _progress(tmp_path / "corrupt" / "checkpoints" / "last.ckpt")
    assert step > 0 and epochs == 0  # the batches before the stop are kept


def test_a_trickling_server_counts_as_stalled_not_as_a_slow_success(world, server):
    """A server trickling 1 KB at a time, each write well inside the stall timeout,
    held a batch for minutes without a word. Below data.remote_min_bytes_per_s over a
    remote_timeout_s window the transfer counts as stalled: retried, then the shard's rest is
    skipped like a damaged one (counted by the loaders)."""
    name = sorted(p.name for p in (world["root"] / "train").glob("*.tar"))[0]
    size = (world["root"] / "train" / name).stat().st_size
    assert size > 64 << 10, "the shard must take several windows to trickle"

    def reader(floor: float) -> R.ShardReader:
        return R.ShardReader(lambda n: server.url(f"train/{n}"), {name: size}, 1, 0.5, 0.0, floor)

    whole = (world["root"] / "train" / name).read_bytes()
    assert reader(64 << 10).read(name, 0, size) == whole  # at full speed the floor changes nothing
    server.trickle = (1024, 0.05)  # at most 20 KB/s, one write every 50 ms
    with pytest.raises(DataFormatError, match="bytes/s over .* below data.remote_min_bytes_per_s=65536"):
        reader(64 << 10).read(name, 0, size)


@pytest.mark.slow
def test_a_validation_that_lost_a_chunk_says_so_and_never_ranks(tiny_world, tmp_path):
    """With chunks lost, val/t_rel_mean was computed over what loaded and competed for
    the top-k checkpoints with complete validations. Now the validation logs how many chunks it
    lost and how many sequences it scored, and its t_rel_mean is inf: it never ranks."""
    import csv
    import json as _json
    import shutil

    from dvlo4d.config import load_config
    from dvlo4d.training.train import csv_metrics_files, fit, run_dir

    val = tmp_path / "val"
    shutil.copytree(tiny_world["val"], val)
    last = _json.loads((val / "manifest.json").read_text())["clips"][-1]  # 08's last chunk, its shard's end
    name, offset, size = last["members"][-1]

    class CutTheLastChunk(L.Callback):  # once the set is open (opening checks the shard sizes)
        def on_train_start(self, trainer, pl_module) -> None:
            with open(val / last["shard"], "r+b") as f:
                f.truncate(offset + size // 2)

    world = {**tiny_world, "val": val}
    cfg = load_config(
        TINY, tiny_overrides(world, tmp_path, **{"trainer.max_epochs": 1, "data.max_corrupt_fraction": 0.5})
    )
    fit(cfg, [CutTheLastChunk()])
    with open(csv_metrics_files(run_dir(cfg))[-1]) as f:
        row = next(r for r in csv.DictReader(f) if r.get("val/chunks_skipped"))
    assert float(row["val/chunks_skipped"]) == 1 and float(row["val/sequences_scored"]) == 1
    assert float(row["val/t_rel_mean"]) == float("inf")
