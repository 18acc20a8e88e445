"""Plots (real PNGs of the right size), run outputs (pose files, metrics.json/csv, table.md),
baselines, the LiDAR->camera trajectory writer and the ``dvlo4d metrics`` command."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from dvlo4d.cli import main
from dvlo4d.data.kitti import read_poses, write_poses
from dvlo4d.evaluation.report import write_run_outputs
from dvlo4d.evaluation.trajectories import (
    lidar_relative_to_cam_trajectory,
    mean_relative_translation,
    mean_velocity_trajectory,
    reference_baselines,
    write_lidar_relative_poses,
    zero_motion_trajectory,
)
from dvlo4d.evaluation.viz import (
    plot_errors_per_length,
    plot_sequence_bars,
    plot_trajectory,
    save_figure,
    save_trajectory_plot,
)
from dvlo4d.geometry import kitti_relative_lidar_poses
from dvlo4d.metrics import kitti_odometry_errors, kitti_odometry_errors_pooled
from tests.helpers.paths import KITTI_TR_04_10


@pytest.fixture(scope="module")
def pairs(kitti_fixture: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {
        s: (
            read_poses(kitti_fixture / "poses" / f"{s}.txt"),
            read_poses(kitti_fixture / "estimates" / "example_1" / f"{s}.txt"),
        )
        for s in ("09", "10")
    }


def assert_png(path: Path, width: int, height: int) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)  # (H, W, 4) float in [0, 1]
    assert img.shape[:2] == (height, width)
    rgb = img[..., :3].reshape(-1, 3)
    assert rgb.std(axis=0).max() > 0.05  # not a blank canvas
    assert (rgb.min(axis=1) < 0.5).mean() > 0.005  # some dark ink (lines, text)


# ----------------------------------------------------------------------------- plots


def test_plots_are_png_of_the_right_size(pairs, tmp_path):
    gt, est = pairs["10"]
    fig = plot_trajectory(gt, {"example": est}, title="10", figsize=(5.0, 4.0))
    save_figure(fig, tmp_path / "traj.png", dpi=80)
    assert_png(tmp_path / "traj.png", 400, 320)
    res = {s: kitti_odometry_errors(g, e) for s, (g, e) in pairs.items()}
    save_figure(plot_errors_per_length(res), tmp_path / "len.png", dpi=50)
    assert_png(tmp_path / "len.png", 500, 200)
    table = {"a": {s: (r.t_rel, r.r_rel) for s, r in res.items()}, "b": {"09": (1.0, 0.5), "mean": (math.nan, 0.1)}}
    fig = plot_sequence_bars(table)
    assert len(fig.axes[0].patches) == 2 * 3  # two methods over the labels 09, 10, mean
    save_figure(fig, tmp_path / "sub" / "bars.png")
    assert_png(tmp_path / "sub" / "bars.png", 1000, 400)


def test_trajectory_plot_draws_the_top_view(pairs, tmp_path):
    gt, est = pairs["09"]
    fig = plot_trajectory(gt, {"est": est})
    xs, ys = fig.axes[0].lines[0].get_data()
    np.testing.assert_array_equal(xs, gt[:, 0, 3])
    np.testing.assert_array_equal(ys, gt[:, 2, 3])
    assert_png(save_trajectory_plot(tmp_path / "t.png", gt, {"est": est}, dpi=60), 360, 360)
    single = plot_trajectory(gt, est)  # one estimate, no mapping
    np.testing.assert_array_equal(single.axes[0].lines[1].get_data()[1], est[:, 2, 3])
    assert [t.get_text() for t in single.axes[0].get_legend().get_texts()] == ["ground truth", "estimate", "start"]


def test_errors_per_length_plot_says_which_lengths_are_missing(pairs):
    gt, est = pairs["10"]
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    n = int(np.searchsorted(dist, 250.0))  # a 250 m stretch: segments of 100 and 200 m only
    short = kitti_odometry_errors(gt[:n], est[:n])
    fig = plot_errors_per_length({"10 (250 m)": short})
    notes = [t.get_text() for t in fig.texts]
    assert notes == [
        "only 100, 200 m segments exist here; none of 300, 400, 500, 600, 700, 800 m (the trajectories are shorter)"
    ]
    assert [t.get_text() for t in plot_errors_per_length({"10": kitti_odometry_errors(gt, est)}).texts] == []
    with pytest.warns(RuntimeWarning, match="no KITTI segment"):
        tiny = kitti_odometry_errors(gt[:20], est[:20])
    assert "no segment of any length" in plot_errors_per_length({"x": tiny}).texts[0].get_text()


def test_run_plots_show_every_method_of_the_table(pairs, tmp_path, monkeypatch):
    import dvlo4d.evaluation.report as report

    drawn = {}  # file name -> the data the plot was drawn from

    def recording(real):
        def save(path, *args, **kwargs):
            drawn[Path(path).name] = args
            return real(path, *args, **kwargs)

        return save

    for name in ("save_trajectory_plot", "save_sequence_bars_plot"):
        monkeypatch.setattr(report, name, recording(getattr(report, name)))
    baselines = reference_baselines({s: g for s, (g, _) in pairs.items()})
    baselines["KISS-ICP"] = {s: e for s, (_, e) in pairs.items()}  # any third row
    scores = write_run_outputs(tmp_path, pairs, baselines=baselines, method="Example")
    names = [m.name for m in scores]
    assert names == ["Example", "Zero motion", "Mean velocity", "KISS-ICP"]
    gt, estimates = drawn["trajectory_09.png"][:2]
    assert list(estimates) == names
    legend = plot_trajectory(gt, estimates).axes[0].get_legend().get_texts()
    assert [t.get_text() for t in legend] == ["ground truth", *names, "start"]
    bars = drawn["sequences.png"][0]
    assert list(bars) == names and bars["Mean velocity"]["10"] == pytest.approx(
        (scores[2].sequences["10"].kitti.t_rel, scores[2].sequences["10"].kitti.r_rel)
    )
    fig = plot_sequence_bars(bars)
    assert len(fig.axes[0].patches) == 4 * 3  # four methods over 09, 10, mean
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == names


# ----------------------------------------------------------------------------- trajectories and baselines


def test_lidar_relative_poses_to_camera_file(pairs, tmp_path):
    gt, _ = pairs["10"]
    rel = kitti_relative_lidar_poses(gt, KITTI_TR_04_10)  # (N-1, 4, 4) LiDAR frame
    cam = lidar_relative_to_cam_trajectory(rel, KITTI_TR_04_10[:3])
    np.testing.assert_allclose(cam, gt, atol=1e-6)
    start = gt[500]
    cam = write_lidar_relative_poses(tmp_path / "p" / "10.txt", rel[500:], KITTI_TR_04_10, start=start)
    np.testing.assert_allclose(read_poses(tmp_path / "p" / "10.txt"), cam, atol=1e-12)
    np.testing.assert_allclose(cam, gt[500:], atol=1e-6)
    # by hand for one pair: C_1 = Tr @ T_rel @ inv(Tr) (from an identity start)
    one = lidar_relative_to_cam_trajectory(rel[:1], KITTI_TR_04_10)
    np.testing.assert_allclose(one[1], KITTI_TR_04_10 @ rel[0] @ np.linalg.inv(KITTI_TR_04_10), atol=1e-12)


def test_baselines(pairs):
    gt, _ = pairs["10"]
    z = zero_motion_trajectory(len(gt), gt[0])
    assert z.shape == gt.shape and np.all(z == gt[0])
    steps = [np.linalg.inv(gt[i - 1]) @ gt[i] for i in range(1, len(gt))]
    mean_t = np.mean([s[:3, 3] for s in steps], axis=0)
    np.testing.assert_allclose(mean_relative_translation(gt), mean_t, atol=1e-12)
    v = mean_velocity_trajectory(len(gt), mean_t, gt[0])
    for k in (1, 10, len(gt) - 1):
        np.testing.assert_allclose(v[k, :3, :3], gt[0, :3, :3], atol=1e-12)
        np.testing.assert_allclose(v[k, :3, 3], gt[0, :3, 3] + k * gt[0, :3, :3] @ mean_t, atol=1e-9)
    b = reference_baselines({"10": gt})
    assert set(b) == {"Zero motion", "Mean velocity"}
    np.testing.assert_allclose(b["Mean velocity"]["10"], v, atol=1e-12)
    fixed = reference_baselines({"10": gt}, mean_translation=[0.0, 0.0, 1.0])["Mean velocity"]["10"]
    np.testing.assert_allclose(fixed[3, :3, 3], gt[0, :3, 3] + 3 * gt[0, :3, :3] @ [0, 0, 1.0], atol=1e-12)
    # zero motion: each segment error is the GT chord over the nominal length
    res = kitti_odometry_errors(gt, z)
    seg = res.segments
    chords = [
        np.linalg.norm((np.linalg.inv(gt[a]) @ gt[b])[:3, 3]) / L
        for a, b, L in zip(seg.first_frame, seg.last_frame, seg.length)
    ]
    assert res.t_rel == pytest.approx(100 * np.mean(chords), abs=1e-9)


# ----------------------------------------------------------------------------- run outputs


def test_write_run_outputs(pairs, tmp_path):
    short_gt = pairs["10"][0][:50]  # < 100 m: no segment, NaN figures
    results = {**pairs, "S1": (short_gt, short_gt.copy())}
    baselines = reference_baselines({s: g for s, (g, _) in results.items()})
    with pytest.warns(RuntimeWarning, match="no KITTI segment"):
        scores = write_run_outputs(tmp_path, results, baselines=baselines, method="Example")
    assert [m.name for m in scores] == ["Example", "Zero motion", "Mean velocity"]
    for s, (_, e) in results.items():
        np.testing.assert_array_equal(read_poses(tmp_path / "poses" / f"{s}.txt"), e)
        np.testing.assert_array_equal(
            read_poses(tmp_path / "baselines" / "zero_motion" / f"{s}.txt"), baselines["Zero motion"][s]
        )
    doc = json.loads((tmp_path / "metrics.json").read_text())  # strict JSON: NaN became null
    ref09 = kitti_odometry_errors(*pairs["09"])
    assert doc["method"] == "Example"
    assert doc["sequences"]["09"]["t_rel"] == pytest.approx(ref09.t_rel, abs=1e-12)
    assert doc["sequences"]["09"]["per_length"]["800"]["num_segments"] == ref09.per_length[800.0].num_segments
    assert doc["sequences"]["S1"]["t_rel"] is None and doc["mean_of_sequences"]["t_rel"] is None
    pooled = kitti_odometry_errors_pooled(pairs)
    assert doc["pooled"]["t_rel"] == pytest.approx(pooled.t_rel, abs=1e-12)
    assert doc["pooled"]["num_segments"] == pooled.num_segments
    assert set(doc["baselines"]) == {"Zero motion", "Mean velocity"}
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    r09 = next(r for r in rows if r["method"] == "Example" and r["sequence"] == "09")
    assert float(r09["t_rel"]) == pytest.approx(ref09.t_rel, abs=1e-12)
    assert next(r for r in rows if r["method"] == "Example" and r["sequence"] == "S1")["t_rel"] == ""
    assert len(rows) == 3 * (3 + 2)
    table = (tmp_path / "table.md").read_text()
    assert (
        "| Method | 09 t_rel | 09 r_rel | 10 t_rel | 10 r_rel | S1 t_rel | S1 r_rel | Mean t_rel | Mean r_rel |"
        in table
    )
    assert f"| Example | {ref09.t_rel:.2f} | {ref09.r_rel:.2f} |" in table and "n/a" in table
    for name in ("trajectory_09", "trajectory_10", "trajectory_S1"):
        assert_png(tmp_path / "plots" / f"{name}.png", 600, 600)
    assert_png(tmp_path / "plots" / "errors_per_length.png", 1000, 400)
    assert_png(tmp_path / "plots" / "sequences.png", 1000, 400)


# ----------------------------------------------------------------------------- the command


def test_metrics_command(kitti_fixture, tmp_path, capsys):
    rc = main(
        [
            "metrics",
            "--gt",
            str(kitti_fixture / "poses"),
            "--est",
            str(kitti_fixture / "estimates" / "example_1"),
            "--sequences",
            "09,10",
            "--out",
            str(tmp_path / "out"),
            "--method",
            "ex1",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    ref = {
        s: kitti_odometry_errors(
            read_poses(kitti_fixture / "poses" / f"{s}.txt"),
            read_poses(kitti_fixture / "estimates" / "example_1" / f"{s}.txt"),
        )
        for s in ("09", "10")
    }
    mean_t = (ref["09"].t_rel + ref["10"].t_rel) / 2
    mean_r = (ref["09"].r_rel + ref["10"].r_rel) / 2
    row = f"| ex1 | {ref['09'].t_rel:.2f} | {ref['09'].r_rel:.2f} | {ref['10'].t_rel:.2f} | {ref['10'].r_rel:.2f} | {mean_t:.2f} | {mean_r:.2f} |"
    assert row in printed
    assert printed.startswith((tmp_path / "out" / "table.md").read_text())
    for name in ("metrics.json", "metrics.csv", "table.md", "poses/09.txt", "plots/trajectory_10.png"):
        assert (tmp_path / "out" / name).is_file()


def test_metrics_command_errors(kitti_fixture, tmp_path, capsys):
    est = tmp_path / "est"
    est.mkdir()
    write_poses(est / "10.txt", read_poses(kitti_fixture / "estimates" / "example_1" / "10.txt")[:-1])
    assert main(["metrics", "--gt", str(kitti_fixture / "poses"), "--est", str(est)]) == 2
    err = capsys.readouterr().err
    assert "10.txt" in err and "1200 poses" in err and "1201" in err
    assert main(["metrics", "--gt", str(kitti_fixture / "poses"), "--est", str(tmp_path / "missing")]) == 2
    assert "not a folder" in capsys.readouterr().err
