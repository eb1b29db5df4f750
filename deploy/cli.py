"""``gcrl``: the one command users type; ``COMMANDS`` names each subcommand's module.

Each command's module is where what it runs lives: a role's in the role's package
(``actor``, ``learner``, ``detector``; the router's in ``deploy``), ``demo`` in ``actors``,
the tools around a run in ``deploy``. A subcommand module exposes ``add_arguments(parser)`` and
``run(args) -> int``. Only the module of the command typed is imported; ``gcrl --help``
imports them all, so each keeps its heavy imports (torch, mujoco, zenoh) inside ``run``. A
``ConfigError`` exits with ``EXIT_CONFIG`` (78: a supervisor must not retry it), a protocol
error or a missing file with 2, Ctrl-C with 130.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from protocol.codec import ProtocolError
from protocol.config_loading import ConfigError
from protocol.exit_status import EXIT_CONFIG

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("actors.demo", "scripted expert grasps; writes what the wrist camera saw"),
    "launch": ("deploy.launch", "start detector, learner and N actors; live view; stop at budget"),
    "actor": ("actors.process", "run one actor process (for multi-host setups)"),
    "learner": ("learner.process", "run the PPO learner process"),
    "detector": ("detector_service.service", "run the batched detector service"),
    "inference": ("inference_service.service", "run the policy inference service (actors.inference = 'service')"),
    "router": ("deploy.router", "run a Zenoh router for multi-host runs"),
    "inspect": ("deploy.inspect_cmd", "summarise an MCAP rollout archive"),
    "export": ("deploy.export_cmd", "render an archived episode to mp4 / gif / png sheet"),
    "recover": ("deploy.recover_cmd", "rebuild an MCAP file cut off by a crash"),
    "eval": ("deploy.evaluate", "evaluate a checkpoint: success rates with intervals"),
    "experiment": ("deploy.experiment", "run a grid of runs from a spec"),
    "report": ("deploy.report", "plots and paper-layout tables from runs"),
    "config": ("deploy.config_cmd", "print every config key with its default and help"),
}


def version() -> str:
    """The installed package's version (pyproject.toml's, through the package metadata)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed_version

    try:
        return installed_version("gcrl")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed: pip install -e .)"


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gcrl", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"gcrl {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is not None and name != only:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                p.set_defaults(_missing=module_name)
                continue
            raise
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only=command if command in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(f"gcrl {args.command}: not available in this build ({args._missing} is missing)", file=sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except ConfigError as exc:  # a distinct status: a supervisor must not retry what cannot start
        print(f"gcrl {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except (ProtocolError, FileNotFoundError) as exc:
        print(f"gcrl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
