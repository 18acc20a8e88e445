"""The README's commands run as written (issue 17, item 2).

``test_marked_readme_blocks_run`` runs every block marked ``<!-- readme-test -->`` in README
order in one fresh folder (synthetic world -> shards -> fit -> resume -> TensorBoard ->
evaluate -> online Odometry), with the small sizes the markers name. The other tests check the
runner itself (a failing block fails) and that every ``dvlo4d`` line of any block parses.
"""
from __future__ import annotations

import os
import shlex
import shutil
import sys
from pathlib import Path

import pytest

from tests.readme_blocks import Block, extract_blocks, run_block

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"


def _blocks() -> list[Block]:
    return extract_blocks(README.read_text())


def _env() -> dict[str, str]:
    """The test's interpreter and its console scripts (dvlo4d, tensorboard) first on PATH;
    one thread per process, as the README's tiny runs use."""
    bindir = str(Path(sys.executable).parent)
    return {"PATH": bindir + os.pathsep + os.environ.get("PATH", ""), "OMP_NUM_THREADS": "1",
            "PYTHONPATH": str(REPO)}


@pytest.mark.timeout(900)  # ~30 s of CPU in 10 processes; on a crowded shared machine far longer
def test_marked_readme_blocks_run(tmp_path):
    pytest.importorskip("embreex")
    marked = [b for b in _blocks() if b.marked]
    text = "\n".join(b.code for b in marked)
    # every workflow of the README is among the tested blocks
    for needle in ("dvlo4d synth", "dvlo4d shards", "dvlo4d fit", "run.ckpt_path=last", "tensorboard",
                   "dvlo4d evaluate", "dvlo4d metrics", "Odometry.from_checkpoint"):
        assert needle in text, f"no marked README block runs {needle!r}"
    shutil.copytree(REPO / "conf", tmp_path / "conf")  # the commands name conf/experiment/*.yaml
    for block in marked:
        run_block(block, tmp_path, _env(), timeout=480)
    # what the sequence must have left behind, checked independently of the blocks' exit codes
    assert (tmp_path / "runs/tiny/checkpoints/last.ckpt").is_file()
    assert (tmp_path / "eval_tiny/table.md").is_file()
    poses = (tmp_path / "eval_tiny/poses/08.txt").read_text().splitlines()
    assert len(poses) == len(list((tmp_path / "data/synth/sequences/08/velodyne").glob("*.bin")))
    import torch
    ckpt = torch.load(tmp_path / "runs/tiny/checkpoints/last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["epoch"] >= 1, "the resume block trained no second epoch"


def test_a_failing_marked_block_fails(tmp_path):
    text = "\n".join([
        "<!-- readme-test -->", "```bash", "echo fine", "```", "",
        "<!-- readme-test -->", "```bash", "echo going; false; echo never", "```", "",
        "<!-- readme-test -->", "```python", "raise SystemExit('python says no')", "```", "",
        "```bash", "not marked, never run", "```",
    ])
    blocks = extract_blocks(text)
    assert [b.marked for b in blocks] == [True, True, True, False]
    assert "fine" in run_block(blocks[0], tmp_path)
    with pytest.raises(AssertionError, match="line 8 .bash. failed with exit code 1") as exc:
        run_block(blocks[1], tmp_path)
    assert "going" in str(exc.value) and "never\n---" not in str(exc.value)
    with pytest.raises(AssertionError, match="python says no"):
        run_block(blocks[2], tmp_path)


def test_marker_replacements_apply_and_a_stale_one_is_an_error(tmp_path):
    text = '<!-- readme-test: "300" -> "3"; "x=\\"a\\"" -> "x=b" -->\n```bash\necho 300 x="a"\n```\n'
    block, = extract_blocks(text)
    assert block.substitutions == (("300", "3"), ('x="a"', "x=b"))
    assert run_block(block, tmp_path).strip() == "3 x=b"
    stale, = extract_blocks('<!-- readme-test: "--frames 300" -> "--frames 9" -->\n```bash\necho hi\n```\n')
    with pytest.raises(ValueError, match="not in the block"):
        stale.runnable_code()
    with pytest.raises(ValueError, match="right above a code fence"):
        extract_blocks("<!-- readme-test -->\n\n```bash\necho hi\n```\n")
    with pytest.raises(ValueError, match="bad readme-test replacement"):
        extract_blocks('<!-- readme-test: 300 -> 3 -->\n```bash\necho\n```\n')


def _dvlo4d_lines() -> list[str]:
    lines = []
    for block in _blocks():
        if block.lang in ("bash", "sh"):
            joined = block.code.replace("\\\n", " ")  # a command continued over lines is one command
            lines += [ln.strip() for ln in joined.splitlines() if ln.strip().startswith("dvlo4d ")]
    return lines


def test_every_readme_command_parses_and_its_config_loads():
    from dvlo4d.cli import build_parser
    from dvlo4d.config import load_config

    lines = _dvlo4d_lines()
    assert len(lines) >= 20
    parser = build_parser()
    for line in lines:
        argv = shlex.split(line, comments=True)[1:]
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            pytest.fail(f"README command does not parse: {line}")
        if getattr(args, "config", None) and args.command in ("fit", "config", "bench"):
            assert (REPO / args.config).is_file(), f"{line}: no {args.config}"
            load_config(REPO / args.config, list(getattr(args, "overrides", []) or []))
