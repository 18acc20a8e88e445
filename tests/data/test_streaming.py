"""Remote shard sets streamed over a real loopback HTTP server (and a pipe: command): the same
clips and bytes as the local loader, rank/worker splits, exact resume, dropped connections,
set-up errors, and a tiny `dvlo4d fit` from a URL."""

from __future__ import annotations

import http.server
import re
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from dvlo4d.config import load_config
from dvlo4d.data import shards as S
from dvlo4d.data.remote import RemoteShardSet, parse_spec
from dvlo4d.data.streaming import buffer_order, stream_plan
from dvlo4d.errors import ConfigError, DataFormatError
from tests.helpers.paths import REPO
from tests.helpers.shard_server import (
    ALL_KEYS,
    B,
    ShardServer,
    module,
    run_epoch,
    world,  # noqa: F401 (the module fixture the tests take)
)
from tests.helpers.tiny_runs import tiny_overrides


def test_source_specs_are_parsed_into_manifest_and_shard_locations():
    p = parse_spec("https://h/kitti/train/")
    assert (p.url("manifest.json"), p.url("a-000001.tar"), p.names) == (
        "https://h/kitti/train/manifest.json",
        "https://h/kitti/train/a-000001.tar",
        None,
    )
    p = parse_spec("https://h/kitti/train/shard-{000000..000002}.tar")
    assert p.names == ("shard-000000.tar", "shard-000001.tar", "shard-000002.tar")
    assert p.url("manifest.json") == "https://h/kitti/train/manifest.json"
    p = parse_spec("pipe:aws s3 cp s3://bucket/t/x-{0..1}.tar -")
    assert (p.url("manifest.json"), p.url("x-0.tar"), p.names) == (
        "pipe:aws s3 cp s3://bucket/t/manifest.json -",
        "pipe:aws s3 cp s3://bucket/t/x-0.tar -",
        ("x-0.tar", "x-1.tar"),
    )
    assert parse_spec("pipe:gsutil cat gs://b/t/").url("m.json") == "pipe:gsutil cat gs://b/t/m.json"
    with pytest.raises(ConfigError, match="exactly one word"):
        parse_spec("pipe:cat a.tar b.tar")


def test_shuffle_buffer_order_is_a_seeded_permutation_within_reach():
    order = buffer_order(50, 4, np.random.default_rng(0))
    assert sorted(order) == list(range(50)) and order != list(range(50))
    assert order == buffer_order(50, 4, np.random.default_rng(0))
    # the buffer holds 4 items: output position p is an input read by then (p + 4 inputs)
    assert all(i < p + 4 for p, i in enumerate(order))
    assert buffer_order(7, 1, np.random.default_rng(0)) == list(range(7))


def test_one_http_epoch_sees_the_local_clips_with_the_same_bytes(world):
    server = world["server"]
    local = module(world)
    remote = module(world, train_shards=server.url("train/"))
    assert type(remote.train_shards) is RemoteShardSet and len(remote.train_dataloader()) == len(ALL_KEYS) // B
    got, want = run_epoch(remote, 0), run_epoch(local, 0)
    assert len(got) == len(want) == len(ALL_KEYS) // B
    assert Counter(k for b in got for k in b.keys) == Counter(ALL_KEYS)
    assert sum(b.read.corrupt_skipped for b in got) == 0
    by_key = {k: b.grids[i] for b in want for i, k in enumerate(b.keys)}
    for b in got:  # the transforms are seeded per (epoch, clip): equal grids = equal decoded bytes
        assert all(torch.equal(b.grids[i], by_key[k]) for i, k in enumerate(b.keys))
    entry = remote.train_shards.clips[5]
    blob = remote.train_shards.read_range(entry.shard, entry.offset, entry.nbytes)
    assert blob == (world["root"] / "train" / entry.shard).read_bytes()[entry.offset : entry.offset + entry.nbytes]
    assert [b.keys for b in got] == remote.train_dataset().batch_keys(0)
    # validation over HTTP: the same chunks, in frame order, with the memory reset flags
    val_remote = module(world, stage="validate", val_shards=server.url("val/"))
    val_local = module(world, stage="validate")
    before = len(server.log)
    a, b = list(val_remote.val_dataloader()), list(val_local.val_dataloader())
    val_shards = {c.shard for c in val_local.eval_shards["val"].clips}
    assert len([r for r in server.log[before:] if r[0].startswith("val/v")]) == len(val_shards) == 2  # one request each
    assert [x.chunk.index for x in a] == [0, 1, 2] and [x.chunk.is_first for x in a] == [True, False, False]
    assert all(torch.equal(x.grids, y.grids) for x, y in zip(a, b)) and len(a) == len(b)


def test_two_ranks_two_workers_disjoint_equal_and_pure(world):
    url = world["server"].url("train/")
    per_rank = []
    for rank in (0, 1):
        dm = module(world, rank=rank, size=2, num_workers=2, train_shards=url)
        keys = [b.keys for b in run_epoch(dm, 3)]
        assert keys == dm.train_dataset().batch_keys(3)  # what the pure plan says, in order
        assert keys == [b.keys for b in run_epoch(module(world, rank=rank, size=2, num_workers=2, train_shards=url), 3)]
        assert len(keys) == len(dm.train_dataloader()) == len(ALL_KEYS) // (2 * B)
        per_rank.append([k for b in keys for k in b])
    assert not set(per_rank[0]) & set(per_rank[1])
    assert len(set(per_rank[0] + per_rank[1])) == 2 * 4 * B
    plans = [stream_plan(module(world).train_shards.clips, B, 5, e, 0, 2, 2, 4) for e in (3, 4)]
    assert plans[0] != plans[1]  # a new order every epoch
    for p in plans[0]:  # every worker streams a contiguous run of whole shards' clips, batches from it
        assert sorted(i for b in p.batches for i in b) == sorted(p.block)


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_mid_epoch_over_http_matches_and_skips_consumed_shards(world, workers):
    server = world["server"]
    url = server.url("train/")
    full = run_epoch(module(world, num_workers=workers, train_shards=url, shuffle_buffer=2), 1)
    first = len(server.log)
    resumed = module(world, num_workers=workers, train_shards=url, shuffle_buffer=2)
    resumed.set_epoch(1)
    resumed.load_state_dict({"epoch": 1, "batches_done": 6})
    rest = list(resumed.train_dataloader())
    assert [b.keys for b in rest] == [b.keys for b in full[6:]]
    assert all(torch.equal(a.grids, b.grids) for a, b in zip(rest, full[6:]))
    assert resumed.state_dict() == {"epoch": 1, "batches_done": len(full)}
    served = server.log[first:]
    plan = resumed.train_dataset().plan(1)
    clips = resumed.train_shards.clips
    done = {clips[i].key for p in plan for k, b in enumerate(p.batches) if p.worker + k * len(plan) < 6 for i in b}
    todo = {clips[i].key for p in plan for k, b in enumerate(p.batches) if p.worker + k * len(plan) >= 6 for i in b}
    for c in clips:  # no byte of a clip already handed out is requested again (Range requests)
        asked = any(p == f"train/{c.shard}" and lo < c.offset + c.nbytes and c.offset < hi for p, lo, hi in served)
        assert asked == (c.key in todo), (c.key, c.key in done)


def test_dropped_connection_is_retried_then_the_shard_rest_is_skipped_and_counted(world):
    server = world["server"]
    url = server.url("train/")
    clean = [b.keys for b in run_epoch(module(world, train_shards=url), 2)]
    shard = module(world).train_shards.clips[7].shard
    server.cut[shard] = (2, 40_000)  # two drops: remote_retries=2 reconnects, Range from where it stopped
    before = len(server.log)
    retried = run_epoch(module(world, train_shards=url), 2)
    assert [b.keys for b in retried] == clean and sum(b.read.corrupt_skipped for b in retried) == 0
    tries = [r for r in server.log[before:] if r[0] == f"train/{shard}"]
    assert len(tries) == 3 and tries[1][1] == tries[0][2] and tries[2][1] == tries[1][2]  # resumed, not restarted
    server.cut[shard] = (None, 40_000)  # every response is cut: given up after 2 retries
    before = len(server.log)
    skipped = run_epoch(module(world, train_shards=url, max_corrupt_fraction=1.0), 2)  # skip-and-count only
    server.cut.clear()
    requests = [r for r in server.log[before:] if r[0] == f"train/{shard}"]
    assert len(requests) == 3  # the first try and 2 retries, then no more requests for that shard
    assert len(skipped) == len(clean)  # the run goes on, same batch count
    lost = [c.key for c in module(world).train_shards.clips if c.shard == shard]
    assert sum(b.read.corrupt_skipped for b in skipped) == len(lost)
    seen = {k for b in skipped for k in b.keys}
    assert seen == set(ALL_KEYS) - set(lost)


def test_a_stalled_connection_times_out_and_the_shard_rest_is_skipped(world):
    server = world["server"]
    entry = module(world).train_shards.clips[4]
    server.cut[entry.shard] = (None, 40_000, 60.0)  # sends 40 kB, then nothing for 60 s
    try:
        t0 = time.monotonic()
        batches = run_epoch(
            module(
                world,
                train_shards=server.url("train/"),
                remote_timeout_s=0.3,
                remote_retries=1,
                max_corrupt_fraction=1.0,
            ),
            0,
        )  # skip-and-count only
        took = time.monotonic() - t0
    finally:
        server.cut.clear()
    lost = {c.key for c in module(world).train_shards.clips if c.shard == entry.shard}
    assert len(batches) == len(ALL_KEYS) // B and sum(b.read.corrupt_skipped for b in batches) == len(lost)
    assert took < 40.0  # two 0.3 s timeouts (and a loaded machine's epoch), not the server's 2 x 60 s stall


def test_setup_errors_name_the_url(world, tmp_path):
    server = world["server"]
    with pytest.raises(DataFormatError, match=re.escape(server.url("nowhere/manifest.json")) + ".*404"):
        module(world, train_shards=server.url("nowhere/"))
    missing = world["root"] / "train" / "train-000003.tar"
    hidden = missing.rename(missing.with_suffix(".hidden"))
    try:
        with pytest.raises(DataFormatError, match=re.escape(server.url("train/train-000003.tar")) + ".*404"):
            module(world, train_shards=server.url("train/"))
    finally:
        hidden.rename(missing)
    with pytest.raises(DataFormatError, match="manifest does not list"):
        RemoteShardSet(server.url("train/train-{000000..000009}.tar"))
    closed = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    port = closed.server_address[1]
    closed.server_close()  # nothing listens there now
    with pytest.raises(DataFormatError, match=f"127.0.0.1:{port}/x/manifest.json.*cannot reach"):
        RemoteShardSet(f"http://127.0.0.1:{port}/x/", timeout_s=2.0)


def test_pipe_command_with_a_brace_pattern_streams_the_chosen_shards(world):
    train = world["root"] / "train"
    dm = module(world, allow_pipe="true", train_shards=f"pipe:cat {train}/train-{{000000..000003}}.tar")
    chosen = {c.key for c in S.ShardSet(train).clips if c.shard <= "train-000003.tar"}
    assert {c.key for c in dm.train_shards.clips} == chosen and len(chosen) == 12
    batches = run_epoch(dm, 0)
    assert Counter(k for b in batches for k in b.keys) == Counter(chosen)
    with pytest.raises(DataFormatError, match="cannot read"):
        RemoteShardSet(f"pipe:cat {tmp_missing(train)}/x.tar")


def tmp_missing(train: Path) -> Path:
    return train / "no-such-folder"


@pytest.mark.slow
def test_tiny_fit_streams_its_training_clips_over_http(tiny_world, tmp_path):
    from dvlo4d.training.train import fit

    server = ShardServer(tiny_world["train"].parent)
    try:
        url = server.url(f"{tiny_world['train'].name}/")
        cfg = load_config(
            REPO / "conf/experiment/tiny.yaml",
            tiny_overrides(
                tiny_world,
                tmp_path,
                **{"data.train_shards": url, "data.train_sequences": "[00]", "data.val_sequences": "[]"},
            ),
        )
        fit(cfg)
        assert server.bytes_of(tiny_world["train"].name) > 0
    finally:
        server.close()
    assert list(tmp_path.rglob("last.ckpt"))


def test_bench_data_streams_a_url_beside_local_random_access(world, capsys):
    import json

    from dvlo4d.cli import main

    sets = ["data.grid_h=16", "data.grid_w=128", "data.image_h=32", "data.image_w=96"]
    assert (
        main(
            [
                "bench",
                "data",
                "--shards",
                world["server"].url("train/"),
                "--sequences",
                "00",
                "--batch-size",
                "2",
                "--batches",
                "2",
                "--workers",
                "0",
                *sets,
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["clips"] == 4 and out["download_mb_per_s"] > 0
    (stream,), (local,) = out["streaming"], out["local_random_access"]
    assert stream["clips"] == local["clips"] == 4 and stream["batches"] == local["batches"] == 2
    assert stream["mb_per_s"] > 0 and out["streaming_vs_local_clips_per_s"][0] == pytest.approx(
        stream["clips_per_s"] / local["clips_per_s"], abs=1e-3
    )
