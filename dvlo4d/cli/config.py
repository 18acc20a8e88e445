"""``dvlo4d config``: print a resolved experiment config, the packaged configs, or the config reference.

``--config`` takes a YAML path or the name of a config that ships with the package (``demo``,
``tiny``, ``kitti_paper``, ``argoverse``, ``ablation/no_tiu``; ``--list`` shows them all with
their files, and the SLURM template's)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dvlo4d.cli.help import command_parser

REFERENCE_PAGE = "docs/CONFIG.md"  # the page that embeds the generated reference (a test keeps it current)


def _run(args: argparse.Namespace) -> int:
    if args.reference or args.update_reference:
        from dvlo4d.config.reference import embed_in, reference_markdown

        if args.update_reference:
            path = Path(args.update_reference)
            path.write_text(embed_in(path.read_text(), reference_markdown()))
            print(f"config reference written into {path}")
        else:
            print(reference_markdown())
        return 0
    from dvlo4d.config import SBATCH_TEMPLATE, load_config, packaged_configs, resolve_config, to_yaml

    if args.list:
        configs = packaged_configs()
        canonical = {name: path for name, path in configs.items() if "/" in name or not path.parent.name == "ablation"}
        width = max(map(len, canonical))
        for name, path in canonical.items():
            print(f"{name:<{width}}  {path}")
        print(f"{'slurm':<{width}}  {SBATCH_TEMPLATE}  (sbatch template: copy it, or sbatch it as it is)")
        return 0
    if args.path:
        print(resolve_config(args.config) if args.config else SBATCH_TEMPLATE)
        return 0

    print(to_yaml(load_config(args.config, args.overrides)), end="")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = command_parser(
        sub,
        "config",
        help="print a resolved config, the packaged configs or the config reference",
        description=__doc__,
        examples=(
            "dvlo4d config --config tiny trainer.max_epochs=2",
            "dvlo4d config --config conf/experiment/kitti_paper.yaml",
            "dvlo4d config --list                 # the packaged configs and their files",
            "dvlo4d config --path                 # the SLURM template's file (copy it to edit)",
            "dvlo4d config --reference",
            f"dvlo4d config --update-reference {REFERENCE_PAGE}",
        ),
    )
    p.add_argument(
        "--config",
        help="experiment YAML or packaged config name, e.g. tiny, demo, kitti_paper (default: the schema's defaults)",
    )
    p.add_argument("--list", action="store_true", help="list the packaged configs (names for --config) and their files")
    p.add_argument(
        "--path",
        action="store_true",
        help="print the file of --config (without --config: the SLURM template train.sbatch)",
    )
    p.add_argument("--reference", action="store_true", help="print every key, default and meaning as Markdown")
    p.add_argument(
        "--update-reference",
        "--update-readme",
        dest="update_reference",
        metavar="FILE",
        help=f"write the reference between the config-reference markers of FILE ({REFERENCE_PAGE}; "
        "default: none, print only)",
    )
    p.add_argument("overrides", nargs="*", help="dotted key=value overrides")
    p.set_defaults(func=_run)
