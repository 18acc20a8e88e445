"""``dvlo4d config``: print the resolved config of an experiment, or the config reference."""
from __future__ import annotations

import argparse

from dvlo4d.cli_help import command_parser
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    if args.reference or args.update_readme:
        from dvlo4d.config_reference import embed_in, reference_markdown

        if args.update_readme:
            path = Path(args.update_readme)
            path.write_text(embed_in(path.read_text(), reference_markdown()))
            print(f"config reference written into {path}")
        else:
            print(reference_markdown())
        return 0
    from omegaconf import OmegaConf

    from dvlo4d.config import load_config

    print(OmegaConf.to_yaml(load_config(args.config, args.overrides), resolve=True), end="")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(sub, "config", help="print a resolved config or the config reference",
                       description=__doc__, examples=(
                           "dvlo4d config --config conf/experiment/tiny.yaml trainer.max_epochs=2",
                           "dvlo4d config --reference",
                           "dvlo4d config --update-readme README.md",
                       ))
    p.add_argument("--config", help="experiment YAML (default: the schema's defaults)")
    p.add_argument("--reference", action="store_true", help="print every key, default and meaning as Markdown")
    p.add_argument("--update-readme", metavar="README", help="write the reference between the markers of this README file (default: none, print only)")
    p.add_argument("overrides", nargs="*", help="dotted key=value overrides")
    p.set_defaults(func=_run)
