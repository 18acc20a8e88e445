"""``dvlo4d bench grouping``: window grouping on the grid vs a brute-force kNN, same scan, same run.

For each set-conv level of the config the queries are the strided pixels of the level below
(paper size: 3600 queries in the 64 x 1800 input at l0). The window grouping
(:func:`dvlo4d.model.grouping.group_window`, random-K as in training and nearest-K) is timed
against the brute-force alternative it replaces: ``torch.cdist`` from every query to every
support point plus ``topk`` (chunked over queries so its distance matrix fits in memory), with
the same radius. ``speedup`` = brute-force time / window random-K time. ``window_recall`` is
the share of the brute-force K nearest that the window's nearest-K also finds (how much the
window limit changes the neighbourhood).
"""

from __future__ import annotations

import argparse
import statistics
import time

NAME = "grouping"
HELP = "window grouping vs brute-force kNN (torch.cdist + topk) on a paper-size scan (JSON)"
EXAMPLES = ("dvlo4d bench grouping --threads 1", "dvlo4d bench grouping --device cuda --iters 20")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        default="conf/experiment/kitti_paper.yaml",
        help="experiment YAML (its model and data grid are used)",
    )
    parser.add_argument("overrides", nargs="*", help="dotted key=value config overrides, e.g. data.grid_w=900")
    parser.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1, ...")
    parser.add_argument("--batch-size", type=int, default=1, help="scans grouped at once")
    parser.add_argument("--iters", type=int, default=5, help="timed repetitions (median reported)")
    parser.add_argument("--chunk", type=int, default=1024, help="queries per cdist chunk")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads, 0 = torch's own choice")


def _timed(fn, iters: int, device) -> float:
    import torch

    fn()
    times = []
    for _ in range(iters):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def brute_force_knn(query, support, k: int, radius: float, chunk: int):
    """K nearest support points of every query over the WHOLE scan: query (B, Nq, 3), support
    (B, Ns, 3) -> index (B, Nq, K), mask (B, Nq, K) (valid, non-empty, within ``radius``)."""
    import torch

    s_ok = (support != 0).any(-1)  # (B, Ns)
    q_ok = (query != 0).any(-1)  # (B, Nq)
    idx, mask = [], []
    for start in range(0, query.shape[1], chunk):
        q = query[:, start : start + chunk]
        d = torch.cdist(q, support)  # (B, n, Ns)
        d = torch.where(s_ok[:, None, :], d, torch.full_like(d, float("inf")))
        val, ind = d.topk(k, dim=-1, largest=False)
        idx.append(ind)
        mask.append((val <= radius) & q_ok[:, start : start + chunk, None])
    return torch.cat(idx, 1), torch.cat(mask, 1)


def run(args: argparse.Namespace) -> dict:
    import torch

    from dvlo4d.benchmarks.model import synthetic_frames
    from dvlo4d.config import load_config
    from dvlo4d.model.config import ModelConfig
    from dvlo4d.model.grouping import group_window, strided_centres

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_config(args.config, args.overrides)
    m = ModelConfig.from_any(cfg.model)
    device = torch.device(args.device)
    H, W = cfg.data.grid_h, cfg.data.grid_w
    grid = synthetic_frames(1, args.batch_size, H, W, 8, 8)[0].grid.to(device)
    support = grid.permute(0, 2, 3, 1).contiguous()  # (B, H, W, 3)
    levels = []
    for l in range(m.num_levels):
        (sh, sw), window, k, radius = m.strides[l], m.sa_windows[l], m.sa_k[l], m.sa_radius[l]
        query = support[:, ::sh, ::sw].contiguous()
        rows = strided_centres(query.shape[1], sh)
        cols = strided_centres(query.shape[2], sw)

        def window_group(nearest: bool, randomise: bool):
            return group_window(
                query, support, rows, cols, window, k, radius, nearest=nearest, wrap=m.wrap_azimuth, randomise=randomise
            )

        q_flat = query.reshape(args.batch_size, -1, 3)
        s_flat = support.reshape(args.batch_size, -1, 3)
        t_random = _timed(lambda: window_group(False, True), args.iters, device)
        t_nearest = _timed(lambda: window_group(True, False), args.iters, device)
        t_brute = _timed(lambda: brute_force_knn(q_flat, s_flat, k, radius, args.chunk), args.iters, device)
        win = window_group(True, False)
        b_idx, b_mask = brute_force_knn(q_flat, s_flat, k, radius, args.chunk)
        found = (b_idx.unsqueeze(-1) == torch.where(win.mask, win.index, -1).unsqueeze(-2)).any(-1)
        recall = float((found & b_mask).sum() / b_mask.sum().clamp_min(1))
        levels.append(
            {
                "level": l,
                "queries": int(q_flat.shape[1]),
                "support_points": int(s_flat.shape[1]),
                "window": list(window),
                "k": k,
                "radius_m": radius,
                "window_random_k_ms": t_random,
                "window_nearest_k_ms": t_nearest,
                "brute_force_cdist_topk_ms": t_brute,
                "speedup": t_brute / t_random,
                "window_recall": recall,
            }
        )
        support = query
    return {
        "config": args.config,
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else f"cpu ({torch.get_num_threads()} threads)",
        "grid": [H, W],
        "batch_size": args.batch_size,
        "levels": levels,
    }
