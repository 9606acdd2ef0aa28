"""``bridgecam`` command line: one subcommand per installed distribution's command.

Each distribution registers its commands in the ``bridgecam.commands`` entry-point group (its ``pyproject.toml``);
the value is a module with ``add_arguments(parser)`` and ``run(args) -> int``, and its docstring's first line is
the command's description. Only the chosen command's module is imported, so ``bridgecam capture`` on a pier host
never imports what the central host runs, and a command whose distribution is not installed says so.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points
from types import ModuleType

GROUP = "bridgecam.commands"

# The distribution that provides each command, for the message when it is not installed here.
PROVIDER: dict[str, str] = {
    "capture": "services/capture",
    "detect": "services/detect",
    "compensate": "services/compensate",
    "rebaseline": "services/compensate",
    "recover-datum": "services/compensate",
    "store": "services/store",
    "query": "services/store",
    "view": "services/view",
    "router": "services/common",
    "status": "services/common",
    "notify": "services/notify",
    "acl": "services/common",
    "sim": "sim",
    "demo": "app",
    "run": "app",
    "process": "app",
    "reprocess": "app",
    "report": "app",
}


def installed_commands() -> dict[str, str]:
    """Installed commands, name -> module path, from the ``bridgecam.commands`` entry points."""
    return {ep.name: ep.value for ep in entry_points(group=GROUP)}


def describe(module: ModuleType) -> str:
    """The first line of a command module's docstring, without its leading command name in backquotes."""
    first = (module.__doc__ or "").strip().splitlines()[0] if module.__doc__ else ""
    return first.split(": ", 1)[1] if first.startswith("``") and ": " in first else first


def _base_parser(commands: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bridgecam",
        description="Multi-point bridge displacement monitoring with one Scheimpflug camera. "
        f"Installed commands: {', '.join(sorted(commands)) or 'none'}.",
    )
    parser.add_argument("--log-level", default=os.environ.get("BRIDGECAM_LOG", "INFO"), help="DEBUG, INFO, WARNING")
    return parser


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser with a subparser for ``command`` (imported), or for every installed command if None."""
    commands = installed_commands()
    parser = _base_parser(list(commands))
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in sorted(commands) if command is None else [command]:
        module = importlib.import_module(commands[name])
        help_text = describe(module)
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _chosen_command(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv`` (skipping the global ``--log-level VALUE``), or None."""
    it = iter(argv)
    for token in it:
        if token == "--log-level":
            next(it, None)
        elif not token.startswith("-"):
            return token
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = installed_commands()
    command = _chosen_command(argv)
    if command is not None and command not in commands:
        where = PROVIDER.get(command)
        hint = f" (it comes with `pip install ./{where}`)" if where else ""
        print(f"bridgecam: command {command!r} is not installed here{hint}", file=sys.stderr)
        return 2
    parser = build_parser(command) if command is not None else build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if os.environ.get("RUST_LOG"):  # zenoh's own log (routing, queries), for a diagnosis: RUST_LOG=zenoh=debug
        import zenoh

        zenoh.init_log_from_env_or("error")
    run: Callable[[argparse.Namespace], int] = args._run
    profile = getattr(args, "profile", None)
    profiler = None
    if profile:  # a service's worker runs on this thread: its hot path (bench/throughput.py --profile)
        import cProfile

        profiler = cProfile.Profile()
        profiler.enable()
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:  # interrupted (SIGINT, or SIGTERM where a command maps it): never a success
        return 130
    finally:
        if profiler is not None:
            profiler.disable()
            profiler.dump_stats(profile)


if __name__ == "__main__":
    sys.exit(main())
