"""The record of a study on the ``tunnel`` world (``dvlo4d study --camera-summary FILE``): whether
the camera carries the pose where the LiDAR's geometry cannot (docs/ABLATIONS.md, "A world where
the camera matters").

From a study folder (``results.json``, ``diagnosis.json`` of ``--diagnose full`` with the
``image_noise`` intervention) and its demo world, it writes one JSON object:

* ``seeds``: the training seeds that finished both ``full`` and ``no_sqf`` (the means below are
  over these seeds), ``seed_list`` the seeds themselves;
* ``full_t_rel_mean``, ``no_sqf_t_rel_mean``: held-out mean t_rel (%) of the two rows;
* ``kiss_icp_t_rel_mean``: KISS-ICP's mean t_rel (%) on the same held-out sequences (one run:
  KISS-ICP has no seed), with ``kiss_icp_t_rel`` per sequence;
* ``image_noise_delta_ci``: ``[lo, hi]``, the paired 95 % t-interval of t_rel(image noise) -
  t_rel(full) in t_rel points over the seeds that have both (``image_noise_seeds``);
* ``rows``: every row of the study with its seeds and mean held-out t_rel, for the other fusers.

KISS-ICP's figures are kept in ``<out>/kiss_icp_heldout.json`` (per held-out sequence), so a
second summary does not run it again.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from dvlo4d.errors import ConfigError
from dvlo4d.study.results import Results
from dvlo4d.study.stats import mean_sd, paired

KISS_CACHE = "kiss_icp_heldout.json"


def kiss_icp_heldout(kitti_root: Path, sequences: list[str], cache: Path, progress: bool = False) -> dict[str, float]:
    """KISS-ICP's t_rel (%) on each sequence of ``kitti_root`` (cached in ``cache``)."""
    from dvlo4d.evaluation.evaluate import kiss_icp_row_possible, kiss_icp_trajectory, kitti_source
    from dvlo4d.evaluation.report import evaluate_method

    done = json.loads(cache.read_text()) if cache.is_file() else {}
    todo = [s for s in sequences if s not in done]
    if todo and not kiss_icp_row_possible():
        raise ConfigError("the camera summary needs KISS-ICP: pip install 'dvlo4d[baselines]'")
    for seq in todo:
        source = kitti_source(kitti_root, seq)
        est = kiss_icp_trajectory(source, 1, source.gt_cam[0], progress)
        t_rel = evaluate_method("KISS-ICP", {seq: (source.gt_cam, est)}).mean_t_rel
        if not math.isfinite(t_rel):
            raise ConfigError(
                f"{kitti_root}: sequence {seq} is shorter than KITTI's shortest segment (100 m): "
                "KISS-ICP has no t_rel there; hold out longer sequences"
            )
        done[seq] = t_rel
        cache.write_text(json.dumps(done, indent=2) + "\n")
    return {s: done[s] for s in sequences}


def _held_out_t_rel(records: list[dict], row: str) -> dict[int, float]:
    return {int(r["seed"]): r["t_rel_mean"] for r in records if r["row"] == row}


def camera_world_summary(out: Path, progress: bool = False) -> dict:
    """The summary of the study in ``out`` (module doc)."""
    from dvlo4d.study.diagnose import diagnosis_results

    data = Results(Path(out) / "results.json").load()
    study = data["study"]
    if study is None:
        raise ConfigError(f"{Path(out) / 'results.json'}: no study there (run dvlo4d study first)")
    world = study["world"]
    if world.get("data") != "demo":
        raise ConfigError(f"{out}: the camera summary reads a study on a demo world (--data demo), not {world}")
    records = data["records"]
    full, no_sqf = _held_out_t_rel(records, "full"), _held_out_t_rel(records, "no_sqf")
    seeds = sorted(set(full) & set(no_sqf))
    if not seeds:
        raise ConfigError(f"{out}: no seed finished both rows full and no_sqf (dvlo4d study --rows full,no_sqf)")
    diag = diagnosis_results(out).load()["records"] if (Path(out) / "diagnosis.json").is_file() else []

    def diagnosed(name: str) -> dict[int, float]:
        return {int(r["seed"]): r["t_rel_mean"] for r in diag if r["row"] == "full" and r["intervention"] == name}

    noise = paired(diagnosed("none"), diagnosed("image_noise"))
    heldout = list(world["heldout"])
    kiss = kiss_icp_heldout(Path(world["world"]) / "kitti", heldout, Path(out) / KISS_CACHE, progress)
    rows = {}
    for row in dict.fromkeys(r["row"] for r in records):
        got = _held_out_t_rel(records, row)
        rows[row] = {"seeds": sorted(got), "t_rel_mean": mean_sd(list(got.values()))[0]}
    return {
        "preset": study.get("preset") or world.get("preset"),
        "heldout_sequences": heldout,
        "budget": study["budget"],
        "seeds": len(seeds),
        "seed_list": seeds,
        "full_t_rel_mean": mean_sd([full[s] for s in seeds])[0],
        "no_sqf_t_rel_mean": mean_sd([no_sqf[s] for s in seeds])[0],
        "kiss_icp_t_rel_mean": sum(kiss.values()) / len(kiss),
        "kiss_icp_t_rel": kiss,
        "image_noise_delta_ci": [noise.ci_low, noise.ci_high] if noise else [math.nan, math.nan],
        "image_noise_delta_mean": noise.mean if noise else math.nan,
        "image_noise_seeds": noise.seeds if noise else [],
        "rows": rows,
    }
