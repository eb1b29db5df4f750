"""``gcrl config``: every setting with its default, range and help, or a resolved config as TOML.

With a config file or ``--set`` (or ``--resolved``) it prints the config those resolve to,
checked as a run would check it: an unknown key or an impossible value fails with the
loader's message (exit status ``EXIT_CONFIG``), never a silent listing of the defaults.
"""

from __future__ import annotations

import argparse

from protocol.config import SystemConfig, backends_reading
from protocol.config_loading import add_config_arguments, config_from_args, describe, to_dict


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument(
        "--resolved", action="store_true",
        help="print the resolved config as TOML (implied by a CONFIG file or --set)",
    )


def run(args: argparse.Namespace) -> int:
    if args.resolved or args.config is not None or args.overrides:
        import tomli_w

        print(tomli_w.dumps(to_dict(config_from_args(SystemConfig, args))), end="")
        return 0
    for key, type_name, default, help_text in describe(SystemConfig):
        section, _, name = key.partition(".")
        readers = backends_reading(name) if section == "detector" else []
        if readers:  # from the backend table: the one place a backend says what it reads
            help_text += f" Read by detector.backend {' / '.join(map(repr, readers))}."
        print(f"{key} ({type_name}) = {default!r}\n    {help_text}")
    return 0
