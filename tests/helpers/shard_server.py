"""A loopback HTTP server of a shard folder (range requests, a request log, injectable drops and
stalls), the module fixture serving a small world, and a datamodule streaming from it."""

from __future__ import annotations

import http.server
import re
import threading
import time
from pathlib import Path

import pytest

from dvlo4d.config import load_config
from dvlo4d.data.datamodule import ClipDataModule
from tests.helpers.kitti_files import make_kitti, write

B = 2


class ShardServer:
    """A ThreadingHTTPServer on 127.0.0.1 serving ``root`` with Range/HEAD support, a request log
    and faults: ``cut[name] = (responses, after, stall_s)`` cuts the next ``responses`` responses
    of file ``name`` (None: all) after ``after`` body bytes: it stalls ``stall_s`` seconds, then
    closes the connection."""

    def __init__(self, root: Path):
        self.root, self.log, self.cut = root, [], {}
        self.lock = threading.Lock()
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
                lo, hi, status = 0, len(data), 200
                m = re.match(r"bytes=(\d+)-(\d*)", self.headers.get("Range", ""))
                if m:
                    lo, hi, status = int(m.group(1)), int(m.group(2) or len(data) - 1) + 1, 206
                self.send_response(status)
                self.send_header("Content-Length", str(hi - lo))
                if status == 206:
                    self.send_header("Content-Range", f"bytes {lo}-{hi - 1}/{len(data)}")
                self.end_headers()
                if not body:
                    return
                stall = 0.0
                with server.lock:
                    fault = server.cut.get(path.name)
                    send = hi - lo
                    if fault is not None and fault[0] != 0:
                        send, stall = min(send, fault[1]), (fault[2] if len(fault) > 2 else 0.0)
                        server.cut[path.name] = (None if fault[0] is None else fault[0] - 1, *fault[1:])
                    server.log.append((path.relative_to(server.root).as_posix(), lo, lo + send))
                self.wfile.write(data[lo : lo + send])
                self.wfile.flush()
                time.sleep(stall)
                self.close_connection = True

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def url(self, path: str = "") -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/{path}"

    def bytes_of(self, prefix: str) -> int:
        return sum(hi - lo for p, lo, hi in self.log if p.startswith(prefix) and p.endswith(".tar"))

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("stream")
    make_kitti(root / "kitti", {"00": 21, "01": 21, "07": 11})
    write(root / "kitti", root / "train", ["00", "01"], clip_len=4, stride=2, shard_size=500_000)  # 18 clips, 6 shards
    write(root / "kitti", root / "val", ["07"], clip_len=4, kind="sequences", shard_size=300_000)
    server = ShardServer(root)
    yield {"root": root, "server": server}
    server.close()


def config(world: dict, **over):
    base = {
        "train_shards": world["root"] / "train",
        "val_shards": world["root"] / "val",
        "test_shards": world["root"] / "val",
        "train_sequences": "[00,01]",
        "val_sequences": "[07]",
        "test_sequences": "[07]",
        "clip_len": 4,
        "batch_size": B,
        "num_workers": 0,
        "grid_h": 16,
        "grid_w": 128,
        "image_h": 32,
        "image_w": 96,
        "remote_retries": 2,
        "remote_timeout_s": 5.0,
    }
    base.update(over)
    return load_config(None, [f"data.{k}={v}" for k, v in base.items()]).data


def module(world: dict, rank: int = 0, size: int = 1, seed: int = 5, stage: str = "fit", **over) -> ClipDataModule:
    dm = ClipDataModule(config(world, **over), seed=seed, rank=rank, world_size=size)
    dm.setup(stage)
    return dm


def run_epoch(dm: ClipDataModule, epoch: int) -> list[dict]:
    dm.set_epoch(epoch)
    return list(dm.train_dataloader())


ALL_KEYS = sorted(f"{s}_{f:06d}" for s in ("00", "01") for f in range(0, 17, 2))  # 18 clips
