"""The commands of the README and the docs pages run as written (issues 17 and 29).

``test_marked_readme_blocks_run`` runs every block marked ``<!-- readme-test -->`` in the README
and in ``docs/*.md`` (docs/STEP_BY_STEP.md first: synthetic world -> shards -> fit -> resume ->
TensorBoard -> evaluate; then the README's online Odometry snippet; then the other pages) in one
fresh folder outside the repository, with the small sizes the markers name. The other tests check
the runner itself (a failing block fails), that every ``dvlo4d`` line of any block parses, and
that every relative link of the README and the docs resolves.
"""

from __future__ import annotations

import os
import re
import shlex
import sys
from pathlib import Path

import pytest

from tests.helpers.paths import REPO
from tests.helpers.readme_blocks import Block, extract_blocks, run_block

README = REPO / "README.md"
FIRST = ("docs/STEP_BY_STEP.md", "README.md")  # the rest of docs/*.md follows, by name


def pages() -> list[Path]:
    """The README and every docs page, in the order their marked blocks run."""
    rest = sorted(p for p in (REPO / "docs").glob("*.md") if p.relative_to(REPO).as_posix() not in FIRST)
    return [REPO / f for f in FIRST] + rest


def _blocks() -> list[Block]:
    out = []
    for page in pages():
        out += extract_blocks(page.read_text(), page.relative_to(REPO).as_posix())
    return out


def _env() -> dict[str, str]:
    """The test's interpreter and its console scripts (dvlo4d, tensorboard) first on PATH;
    one thread per process, as the README's tiny runs use."""
    bindir = str(Path(sys.executable).parent)
    env = {"PATH": bindir + os.pathsep + os.environ.get("PATH", ""), "OMP_NUM_THREADS": "1"}
    return env


@pytest.mark.slow
@pytest.mark.timeout(900)  # ~30 s of CPU in 10 processes; on a crowded shared machine far longer
def test_marked_readme_blocks_run(tmp_path):
    pytest.importorskip("embreex")
    marked = [b for b in _blocks() if b.marked]
    text = "\n".join(b.code for b in marked)
    # every workflow of the README is among the tested blocks
    for needle in (
        "dvlo4d synth",
        "dvlo4d shards",
        "dvlo4d fit",
        "run.ckpt_path=last",
        "tensorboard",
        "dvlo4d evaluate",
        "dvlo4d metrics",
        "Odometry.from_checkpoint",
        "MlflowClient",
    ):
        assert needle in text, f"no marked block of the README or the docs runs {needle!r}"
    # a folder outside the repository, holding a folder named dvlo4d as a clone's parent does: the
    # commands find the packaged configs (conf/experiment/tiny.yaml, tiny) and the snippets the
    # installed package, not that folder (issue 33, item 7)
    (tmp_path / "dvlo4d").mkdir()
    env = {k: v for k, v in {**os.environ, **_env()}.items() if k != "PYTHONPATH"}
    for block in marked:
        run_block(block, tmp_path, env, timeout=480)
    # what the sequence must have left behind, checked independently of the blocks' exit codes
    assert (tmp_path / "runs/tiny/checkpoints/last.ckpt").is_file()
    assert (tmp_path / "eval_tiny/table.md").is_file()
    poses = (tmp_path / "eval_tiny/poses/08.txt").read_text().splitlines()
    assert len(poses) == len(list((tmp_path / "data/synth/sequences/08/velodyne").glob("*.bin")))
    import torch

    ckpt = torch.load(tmp_path / "runs/tiny/checkpoints/last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["epoch"] >= 1, "the resume block trained no second epoch"


def test_a_failing_marked_block_fails(tmp_path):
    text = "\n".join(
        [
            "<!-- readme-test -->",
            "```bash",
            "echo fine",
            "```",
            "",
            "<!-- readme-test -->",
            "```bash",
            "echo going; false; echo never",
            "```",
            "",
            "<!-- readme-test -->",
            "```python",
            "raise SystemExit('python says no')",
            "```",
            "",
            "```bash",
            "not marked, never run",
            "```",
        ]
    )
    blocks = extract_blocks(text)
    assert [b.marked for b in blocks] == [True, True, True, False]
    assert "fine" in run_block(blocks[0], tmp_path)
    with pytest.raises(AssertionError, match="README block at line 8 .bash. failed with exit code 1") as exc:
        run_block(blocks[1], tmp_path)
    assert "going" in str(exc.value) and "never\n---" not in str(exc.value)
    with pytest.raises(AssertionError, match="python says no"):
        run_block(blocks[2], tmp_path)


def test_marker_replacements_apply_and_a_stale_one_is_an_error(tmp_path):
    text = '<!-- readme-test: "300" -> "3"; "x=\\"a\\"" -> "x=b" -->\n```bash\necho 300 x="a"\n```\n'
    (block,) = extract_blocks(text)
    assert block.substitutions == (("300", "3"), ('x="a"', "x=b"))
    assert run_block(block, tmp_path).strip() == "3 x=b"
    (stale,) = extract_blocks('<!-- readme-test: "--frames 300" -> "--frames 9" -->\n```bash\necho hi\n```\n')
    with pytest.raises(ValueError, match="not in the block"):
        stale.runnable_code()
    with pytest.raises(ValueError, match="right above a code fence"):
        extract_blocks("<!-- readme-test -->\n\n```bash\necho hi\n```\n")
    with pytest.raises(ValueError, match="bad readme-test replacement"):
        extract_blocks("<!-- readme-test: 300 -> 3 -->\n```bash\necho\n```\n")


def _dvlo4d_lines() -> list[str]:
    lines = []
    for block in _blocks():
        if block.lang in ("bash", "sh"):
            joined = block.code.replace("\\\n", " ")  # a command continued over lines is one command
            lines += [ln.strip() for ln in joined.splitlines() if ln.strip().startswith("dvlo4d ")]
    return lines


@pytest.mark.slow
def test_every_readme_command_parses_and_its_config_loads():
    from dvlo4d.cli import build_parser
    from dvlo4d.config import load_config
    from dvlo4d.errors import ConfigError

    lines = _dvlo4d_lines()
    assert len(lines) >= 20
    parser = build_parser()
    for line in lines:
        argv = shlex.split(line, comments=True)[1:]
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            pytest.fail(f"command line of the README or docs/ does not parse: {line}")
        overrides = list(getattr(args, "overrides", []) or [])
        if any("$" in o for o in overrides):  # a shell variable (a loop over values): no value to check
            overrides = [o for o in overrides if "$" not in o]
        if getattr(args, "config", None) and args.command in ("fit", "config", "bench") and "$" not in args.config:
            path = args.config if Path(args.config).is_absolute() else REPO / args.config
            try:
                load_config(path if path.is_file() else args.config, overrides)
            except ConfigError as exc:
                pytest.fail(f"command line of the README or docs/: {line}\n{exc}")


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
ANCHOR = re.compile(r'<a id="([^"]+)"')


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[`*_]|<[^>]+>", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = page.read_text()
    heads = [ln.lstrip("#").strip() for ln in text.splitlines() if re.match(r"^#{1,6} ", ln)]
    return {_slug(h) for h in heads} | set(ANCHOR.findall(text))


def _outside_code(text: str) -> str:
    """The page without its fenced code blocks (a link-like line of code is not a link)."""
    return re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)


def test_every_relative_link_resolves():
    bad = []
    checked = 0
    for page in pages():
        for target in LINK.findall(_outside_code(page.read_text())):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto:
                continue
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            checked += 1
            if not dest.exists():
                bad.append(f"{page.relative_to(REPO)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                bad.append(f"{page.relative_to(REPO)}: {target} (no such heading)")
    assert checked > 30
    assert not bad, "broken links:\n" + "\n".join(dict.fromkeys(bad))


def test_the_link_check_sees_headings_and_anchors(tmp_path):
    assert (
        _slug("Why the regression network's first ~600 steps learn nothing (`dvlo4d bench registration`)")
        == "why-the-regression-networks-first-600-steps-learn-nothing-dvlo4d-bench-registration"
    )
    page = tmp_path / "p.md"
    page.write_text('# A page\n\n## Set-up: two commands\n\n<a id="here"></a>text\n')
    assert _anchors(page) == {"a-page", "set-up-two-commands", "here"}
    assert LINK.findall("see [x](docs/TRAINING.md#b) and ![img](p.png) not [y] (z)") == ["docs/TRAINING.md#b", "p.png"]


def test_readme_is_a_door():
    """At most ~250 lines: what it is, set-up, the demo, KITTI and training in brief, links."""
    lines = README.read_text().splitlines()
    assert len(lines) <= 250, len(lines)
    head = "\n".join(lines[:10])
    assert "./setup.sh" in head and "./demo.sh" in head and "./test.sh" in head
