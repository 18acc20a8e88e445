"""One CLI vocabulary: every sub-command's ``--help`` is plain text, ends with examples that parse,
shows every option's help and default, and no flag is spelled two ways (issue 17, item 6)."""

from __future__ import annotations

import argparse
import re
import shlex

import pytest

from dvlo4d import cli
from dvlo4d.cli.help import HelpFormatter, examples_epilog, plain_text

# The agreed vocabulary: options whose help names the thing on the left must be spelled so.
MEANING_TO_FLAG = {
    "progress bar": "--no-progress",
    "torch device": "--device",
    "experiment yaml": "--config",
    "output folder": "--out",
    "torch cpu threads": "--threads",
}
# Spellings that the vocabulary replaced; none may come back.
RETIRED = {
    "--quiet",
    "--output",
    "--out-dir",
    "--output-dir",
    "--cfg",
    "--gpu",
    "--random-seed",
    "--set",
    "--batch-sizes",
    "--sequence",
}


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """Every (path, parser) below ``parser``: ("synth",), ("bench",), ("bench", "model"), ..."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*path, name), sub
                yield from _commands(sub, (*path, name))


COMMANDS = list(_commands(cli.build_parser()))
IDS = [" ".join(p) for p, _ in COMMANDS]


def _help_text(path: tuple[str, ...], capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*path, "--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def _option_entries(text: str) -> dict[str, str]:
    """The help's option entries: first option string -> its whole (wrapped) help text."""
    entries: dict[str, str] = {}
    current = None
    for line in text.split("examples:")[0].splitlines():
        m = re.match(r"^  (-{1,2}[\w-]+)", line)
        if m:
            current = m.group(1)
            entries[current] = line
        elif current and line.startswith("   "):
            entries[current] += " " + line.strip()
        else:
            current = None
    return {k: re.sub(r"\s+", " ", v) for k, v in entries.items()}


def test_every_command_is_walked():
    top = {p[0] for p, _ in COMMANDS}
    assert {"synth", "shards", "fit", "evaluate", "metrics", "demo", "config", "bench"} <= top
    assert {("bench", n) for n in ("data", "grouping", "model", "synth")} <= {p for p, _ in COMMANDS}


@pytest.mark.parametrize("path", [()] + [p for p, _ in COMMANDS], ids=["dvlo4d"] + IDS)
def test_help_is_plain_text_and_ends_with_examples_that_parse(path, capsys):
    text = _help_text(path, capsys)
    assert "`" not in text, f"dvlo4d {' '.join(path)} --help has reST backticks"
    head, sep, tail = text.rpartition("\nexamples:\n")
    assert sep, f"dvlo4d {' '.join(path)} --help has no 'examples:' epilog"
    lines = [ln.strip() for ln in tail.splitlines() if ln.strip()]
    assert lines and all(ln.startswith("dvlo4d ") for ln in lines), tail
    assert any(ln.startswith("dvlo4d " + " ".join(path)) for ln in lines), (
        f"no example of dvlo4d {' '.join(path)} itself"
    )
    parser = cli.build_parser()
    for line in lines:  # each example is a valid command line of this CLI
        argv = shlex.split(line, comments=True)[1:]
        if "--help" in argv or "COMMAND" in argv:
            continue
        try:
            parser.parse_args(argv)
        except SystemExit as exc:  # argparse reports a bad example on stderr
            pytest.fail(f"example does not parse ({exc.code}): {line}\n{capsys.readouterr().err}")


@pytest.mark.parametrize("path,parser", COMMANDS, ids=IDS)
def test_every_option_has_help_and_its_default_shown(path, parser, capsys):
    assert parser.formatter_class is HelpFormatter, f"dvlo4d {' '.join(path)} uses another formatter"
    required_groups = {id(a) for g in parser._mutually_exclusive_groups if g.required for a in g._group_actions}
    entries = _option_entries(_help_text(path, capsys))
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction, argparse._VersionAction)):
            continue
        where = f"dvlo4d {' '.join(path)} {'/'.join(action.option_strings) or action.dest}"
        assert action.help and action.help.strip(), f"{where} has no help text"
        if not action.option_strings or action.nargs == 0 or action.required or id(action) in required_groups:
            continue  # positional, flag or required: no default to show
        entry = entries[action.option_strings[0]]
        assert "default" in entry, f"{where}: its help shows no default: {entry!r}"
        if action.default not in (None, "", argparse.SUPPRESS) and "(default: " in entry:
            assert str(action.default) in entry, f"{where}: shown default is not {action.default!r}: {entry!r}"


def test_no_flag_is_spelled_two_ways():
    """One spelling per thing: no flag that differs from another only by case, '_' vs '-' or a
    plural 's'; no retired spelling; options that mean the agreed things use the agreed flags."""
    spellings: dict[str, set[str]] = {}
    for path, parser in COMMANDS:
        for action in parser._actions:
            for flag in action.option_strings:
                if flag in ("-h", "--help", "--version"):
                    continue
                assert flag not in RETIRED, f"dvlo4d {' '.join(path)} still has the retired {flag}"
                key = "-".join(w.rstrip("s") for w in flag.lstrip("-").lower().replace("_", "-").split("-"))
                spellings.setdefault(key, set()).add(flag)
                text = (action.help or "").lower()
                for meaning, wanted in MEANING_TO_FLAG.items():
                    if meaning in text and flag != wanted:
                        pytest.fail(f"dvlo4d {' '.join(path)} {flag} means {meaning!r}: spell it {wanted}")
    doubles = {k: v for k, v in spellings.items() if len(v) > 1}
    assert not doubles, f"flags spelled two ways: {doubles}"


def test_the_vocabulary_check_catches_a_second_spelling():
    """The normalisation above is not vacuous: it maps the old pairs onto one key."""

    def key(flag):
        return "-".join(w.rstrip("s") for w in flag.lstrip("-").lower().replace("_", "-").split("-"))

    assert key("--baseline") == key("--baselines")
    assert key("--batch-size") == key("--batch_sizes")
    assert key("--no-progress") != key("--progress")


def test_formatter_shows_defaults_and_keeps_epilog_lines():
    p = argparse.ArgumentParser(prog="x", formatter_class=HelpFormatter, epilog=examples_epilog("x --a 1", "x --b"))
    p.add_argument("--a", type=int, default=7, help="an int")
    p.add_argument("--b", default=None, help="a path (default: none)")
    p.add_argument("--c", default=3, help="already says its default 3")
    p.add_argument("--flag", action="store_true", help="a switch")
    text = re.sub(r"\s+", " ", p.format_help())
    assert "an int (default: 7)" in text
    assert "a path (default: none)" in text and "(default: None)" not in text
    assert "already says its default 3 (default" not in text
    assert "a switch (default" not in text
    assert "examples:\n  x --a 1\n  x --b" in p.format_help()
    assert examples_epilog() is None


def test_plain_text_strips_rest_markup():
    assert (
        plain_text("``dvlo4d shards`` writes :class:`~dvlo4d.data.shards.ShardSet` and `x`")
        == "dvlo4d shards writes dvlo4d.data.shards.ShardSet and x"
    )


def test_fit_takes_the_shared_flags_as_their_config_keys():
    """``dvlo4d fit --no-progress`` was rejected and fit had no --seed/--device/
    --threads/--out, though the README says the flags mean the same everywhere."""
    from dvlo4d.cli import build_parser
    from dvlo4d.cli.help import resolve_device, run_flag_overrides
    from dvlo4d.config import load_config

    args = build_parser().parse_args(
        ["fit", "--config", "tiny", "--seed", "3", "--device", "cuda", "--threads", "1", "--out", "/x", "--no-progress"]
    )
    flags = run_flag_overrides(args)
    cfg = load_config(args.config, [*args.overrides, *flags])
    assert (cfg.run.seed, cfg.trainer.accelerator, cfg.trainer.cpu_threads, cfg.run.root) == (3, "gpu", 1, "/x")
    assert cfg.trainer.enable_progress_bar is False
    assert run_flag_overrides(build_parser().parse_args(["fit", "--config", "tiny"])) == []
    assert resolve_device("cpu") == "cpu" and resolve_device("auto") in ("cpu", "cuda")
    assert build_parser().parse_args(["evaluate", "--ckpt", "c", "--shards", "s", "--out", "o"]).device == "auto"
