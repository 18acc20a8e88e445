"""``dvlo4d bench data``: throughput of the training data path (decode + augment + project + collate).

The same clips, in the same order, go through the same :class:`TrainClipDataset` twice: once read
from the clip shards, once straight from the KITTI folder, each with 0, 1 and 2 loader workers
(``--workers``). Without ``--kitti-root`` a synthetic KITTI-layout folder (random structured
scans and images at KITTI's sizes) is written to a temporary folder and sharded first.
Timings include the workers' start-up, as in training (workers are not persistent).

Remote shards (``--shards URL``, any source spec of :mod:`dvlo4d.data.remote`), or the local ones
served over loopback HTTP (``--serve``): the same clips are streamed (the
:class:`~dvlo4d.data.streaming.StreamingTrainDataset` of training) and, after one plain download
of their shards into a temporary folder, read by local random access, in the same run; clips/s,
MB/s of clip bytes and the download's MB/s are reported side by side (the two alternate,
``--repeats`` times each, and each reports its fastest run).
"""

from __future__ import annotations

import argparse
import contextlib
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dvlo4d.data import kitti
from dvlo4d.runtime.files import write_json

if TYPE_CHECKING:  # the shard module imports torch: not at ``dvlo4d --help`` time
    from dvlo4d.data.shards import ClipPlan, RawClip

NAME = "data"
HELP = "train-loader throughput (clips/s, frames/s) from shards and from the KITTI folder"
EXAMPLES = (
    "dvlo4d bench data                                   # a synthetic KITTI-size folder, 0/1/2 workers",
    "dvlo4d bench data --kitti-root /data/kitti --sequences 00 --workers 0,4",
    "dvlo4d bench data --config conf/experiment/kitti_paper.yaml data.grid_w=900",
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", default=None, help="experiment YAML, its data section is used (default: the schema's defaults)"
    )
    p.add_argument(
        "--kitti-root", default=None, help="KITTI odometry root (default: write a synthetic one to a temporary folder)"
    )
    p.add_argument(
        "--shards",
        default=None,
        help="train shard set: a folder (of --kitti-root), or a URL / pipe: command to stream "
        "(default: write one to a temporary folder)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=2,
        help="streaming vs local: alternate this many runs of each, report the fastest",
    )
    p.add_argument(
        "--serve",
        action="store_true",
        help="also serve the local shards over a loopback HTTP server and stream them from there",
    )
    p.add_argument("--sequences", default="00", help="sequences to use")
    p.add_argument("--clip-len", type=int, default=10, help="pairs per clip when writing shards")
    p.add_argument("--batch-size", type=int, default=2, help="clips per batch")
    p.add_argument("--batches", type=int, default=3, help="batches per measurement")
    p.add_argument("--workers", default="0,1,2", help="loader worker counts, comma-separated")
    p.add_argument("--points", type=int, default=120_000, help="points per synthetic scan")
    p.add_argument("overrides", nargs="*", help="dotted key=value config overrides, e.g. data.grid_w=900")


class KittiClipReader:
    """Reads :class:`ClipPlan` clips straight from a KITTI folder (picklable for workers)."""

    def __init__(self, root: str):
        self.root = root
        self._open: dict[str, kitti.KittiSequence] = {}

    def __call__(self, plan: ClipPlan) -> RawClip:
        from dvlo4d.data.shards import read_kitti_clip

        if plan.sequence not in self._open:
            self._open[plan.sequence] = kitti.open_sequence(self.root, plan.sequence)
        return read_kitti_clip(self._open[plan.sequence], plan.first_frame, plan.num_frames, plan.key)


def synthetic_kitti(root: Path, seq: str, frames: int, points: int, seed: int = 0) -> None:
    """A KITTI-layout sequence at KITTI's sizes: 64-ring scans, 376 x 1241 images of random
    17-pixel-wide stripes (PNGs of roughly KITTI's size)."""
    rng = np.random.default_rng(seed)
    calib = kitti.KittiCalib(*(np.array([[718.9, 0, 607.2, 0], [0, 718.9, 185.2, 0], [0, 0, 1, 0]]),) * 4, np.eye(4))
    ring = np.radians(np.linspace(-24.8, 2.0, 64))
    with kitti.KittiSequenceWriter(root, seq, calib) as w:
        for t in range(frames):
            az = rng.uniform(-np.pi, np.pi, points)
            el = ring[rng.integers(0, 64, points)]
            r = rng.uniform(3.0, 60.0, points)
            scan = np.c_[
                r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el), rng.uniform(0, 1, points)
            ].astype(np.float32)
            image = np.repeat(rng.integers(0, 256, (376, 1241 // 17 + 1, 3), dtype=np.uint8), 17, axis=1)[:, :1241]
            pose = np.eye(4)
            pose[2, 3] = 0.8 * t
            w.add_frame(scan, image, pose, 0.1 * t)


def _measure(dataset, workers: int, prefetch: int) -> dict:
    from dvlo4d.data.datamodule import ClipLoader

    loader = ClipLoader(dataset, workers, prefetch)
    t0 = time.perf_counter()
    clips = frames = 0
    for batch in loader:
        clips += batch.clips
        frames += int(batch.frame_index.numel())
    dt = time.perf_counter() - t0
    return {
        "workers": workers,
        "batches": len(loader),
        "clips": clips,
        "seconds": round(dt, 3),
        "clips_per_s": round(clips / dt, 3),
        "frames_per_s": round(frames / dt, 2),
    }


def _measure_stream(make, clips, workers: int, prefetch: int) -> dict:
    """``_measure`` plus MB/s of the clip bytes handed out (every clip is read once)."""
    out = _measure(make(workers), workers, prefetch)
    mb = sum(c.nbytes for c in clips[: out["clips"]]) / 1e6
    return {**out, "mb_per_s": round(mb / out["seconds"], 2)}


def _download(remote, clips, folder: Path) -> float:
    """Copy the shards holding ``clips`` (and a manifest of just those) into ``folder``; MB/s."""
    names = sorted({c.shard for c in clips})
    manifest = dict(remote.manifest)
    manifest["shards"] = [s for s in manifest["shards"] if s["name"] in names]
    manifest["clips"] = [c for c in manifest["clips"] if c["shard"] in names]
    folder.mkdir(parents=True)
    write_json(folder / "manifest.json", manifest, indent=None)
    t0, total = time.perf_counter(), 0
    for s in manifest["shards"]:
        with open(folder / s["name"], "wb") as f:
            for offset in range(0, s["bytes"], 64 << 20):
                chunk = remote.read_range(s["name"], offset, min(64 << 20, s["bytes"] - offset))
                f.write(chunk)
                total += len(chunk)
    remote.reader.close()
    return round(total / 1e6 / (time.perf_counter() - t0), 2)


@contextlib.contextmanager
def _serve(folder: Path) -> Iterator[int]:
    """``python -m http.server`` on 127.0.0.1 for ``folder`` in its own process (so that serving
    does not share the loader's interpreter); yields its port. It ignores Range requests: a
    worker that starts mid-shard reads through from the shard's start."""
    proc = subprocess.Popen(
        [sys.executable, "-u", "-m", "http.server", "0", "--bind", "127.0.0.1", "--directory", str(folder)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        line = proc.stdout.readline()  # "Serving HTTP on 127.0.0.1 port N (http://...) ..."
        match = re.search(r"port (\d+)", line)
        if match is None:
            raise RuntimeError(f"http.server did not start: {line!r}")
        yield int(match.group(1))
    finally:
        proc.kill()
        proc.wait()


def _streaming(args, data, transform, url: str, seqs: list[str], tmp: Path) -> dict:
    """Streaming from ``url`` vs local random access on a downloaded copy of the same shards."""
    from dvlo4d.data.datamodule import TrainClipDataset
    from dvlo4d.data.remote import RemoteShardSet
    from dvlo4d.data.shards import ShardSet
    from dvlo4d.data.streaming import StreamingTrainDataset

    remote = RemoteShardSet(url, int(data.remote_retries), float(data.remote_timeout_s))
    clips = remote.clips_of(seqs)[: args.batch_size * args.batches]
    copy = tmp / "downloaded"
    download = _download(remote, clips, copy)
    local = ShardSet(copy)
    local_clips = local.clips_of(seqs)[: len(clips)]

    def streamed(workers: int):
        return StreamingTrainDataset(
            remote,
            clips,
            transform,
            args.batch_size,
            data.sub_clip_len,
            seed=0,
            augment=bool(data.augment),
            num_workers=workers,
            shuffle_buffer=int(data.shuffle_buffer),
        )

    def random_access(workers: int):
        return TrainClipDataset(
            local.read_clip,
            local_clips,
            transform,
            args.batch_size,
            data.sub_clip_len,
            seed=0,
            augment=bool(data.augment),
        )

    stream, rand = [], []
    for w in [int(w) for w in args.workers.split(",")]:  # alternate, keep each one's fastest run
        runs = [
            (
                _measure_stream(streamed, clips, w, data.prefetch_factor),
                _measure_stream(random_access, local_clips, w, data.prefetch_factor),
            )
            for _ in range(args.repeats)
        ]
        stream.append(min((a for a, _ in runs), key=lambda m: m["seconds"]))
        rand.append(min((b for _, b in runs), key=lambda m: m["seconds"]))
    return {
        "url": url,
        "clips": len(clips),
        "clip_mb": round(sum(c.nbytes for c in clips) / 1e6 / len(clips), 2),
        "download_mb_per_s": download,
        "streaming": stream,
        "local_random_access": rand,
        "streaming_vs_local_clips_per_s": [round(a["clips_per_s"] / b["clips_per_s"], 3) for a, b in zip(stream, rand)],
    }


def run(args: argparse.Namespace) -> dict:
    from dvlo4d.config import load_config
    from dvlo4d.data.datamodule import TrainClipDataset
    from dvlo4d.data.remote import is_remote
    from dvlo4d.data.shards import ClipPlan, ShardSet, WriteConfig, write_shards
    from dvlo4d.data.transforms import ClipTransform

    data = load_config(args.config, args.overrides).data
    if args.shards is not None and is_remote(args.shards):
        if args.serve:
            raise SystemExit("bench data: --serve serves local shards; --shards is already a URL")
        with tempfile.TemporaryDirectory(prefix="dvlo4d-bench-") as tmp:
            return _streaming(
                args,
                data,
                ClipTransform.from_config(data, seed=0),
                args.shards,
                kitti.parse_sequence_list(args.sequences),
                Path(tmp),
            )
    seqs = kitti.parse_sequence_list(args.sequences)
    tmp = tempfile.TemporaryDirectory(prefix="dvlo4d-bench-")
    root = Path(args.kitti_root or Path(tmp.name) / "kitti")
    needed = args.batch_size * args.batches
    if args.kitti_root is None:
        for s in seqs:
            synthetic_kitti(root, s, needed * args.clip_len + 1, args.points)
    shard_dir = args.shards or str(Path(tmp.name) / "bench")
    if args.shards is None:
        write_shards(WriteConfig(str(root), seqs, shard_dir, args.clip_len), progress=False, log=lambda m: None)
    shards = ShardSet(shard_dir)
    clips = shards.clips_of(seqs)[:needed]
    plans = [ClipPlan(c.sequence, c.first_frame, c.num_frames) for c in clips]  # the same clips
    transform = ClipTransform.from_config(data, seed=0)

    def dataset(read, entries):
        return TrainClipDataset(
            read, entries, transform, args.batch_size, data.sub_clip_len, seed=0, augment=bool(data.augment)
        )

    workers = [int(w) for w in args.workers.split(",")]
    result = {
        "clip_len": shards.clip_len,
        "batch_size": args.batch_size,
        "batches": args.batches,
        "grid": [data.grid_h, data.grid_w],
        "image": [data.image_h, data.image_w],
        "frame_step": data.frame_step,
        "lidar_noise_sigma": data.lidar_noise_sigma,
        "points_per_scan": len(shards.read_clip(clips[0], 0, 1).scans[0]),
        "shards": [_measure(dataset(shards.read_clip, clips), w, data.prefetch_factor) for w in workers],
        "kitti_folder": [
            _measure(dataset(KittiClipReader(str(root)), plans), w, data.prefetch_factor) for w in workers
        ],
    }
    if args.serve:
        folder = Path(shard_dir).resolve()
        with _serve(folder.parent) as port:
            url = f"http://127.0.0.1:{port}/{folder.name}/"
            result["remote"] = _streaming(args, data, transform, url, seqs, Path(tmp.name))
    tmp.cleanup()
    return result
