"""``python -m server``: the FaceRelay command line.

``python -m server [serve options]`` runs the live server (the default command);
``python -m server track ...`` tracks video files offline;
``python -m server takes ...`` lists, inspects and exports recorded takes.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from server.cli import DefaultsHelpFormatter, signals

#: sub-command -> module in server.cli providing ``add_arguments(parser)`` and ``run(args) -> int``
COMMANDS = {
    "serve": ("run the live server (the default when no command is given)", "server.cli.serve"),
    "track": ("track video files or image folders offline into JSON Lines", "server.cli.track"),
    "takes": ("list, inspect and export recorded takes", "server.cli.takes"),
}


def _prog() -> str:
    """How the user ran us: the ``facerelay`` console script or ``python -m server``."""
    return "facerelay" if os.path.basename(sys.argv[0] or "") == "facerelay" else "python -m server"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=_prog(),
        description="FaceRelay: real-time facial motion capture from one webcam, "
        "served over WebSocket and UDP to any 3D application.",
        epilog="Run 'python -m server COMMAND --help' for a command's options. "
        "With no command, 'serve' runs.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, module_name) in COMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=DefaultsHelpFormatter)
            p.set_defaults(_unavailable=name)
            continue
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=DefaultsHelpFormatter,
                           epilog=getattr(module, "EPILOG", None))
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None, *, exiting: bool = False) -> int:
    """Run a command.  Ctrl-C / SIGTERM during start-up are deferred (``server.cli.signals``): the
    live server stops cleanly once it can, the other commands exit 130, never with a traceback
    from whatever was being imported.  ``exiting``: the caller exits right after (see :func:`cli`);
    otherwise the signal handlers are put back as they were, for a program calling this in-process."""
    previous = signals.defer()
    signals.set_exiting(exiting)
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in COMMANDS and not argv[0].startswith("-"):
        # (serve, the default command, takes no positional argument: this is a mistyped command)
        sys.stderr.write(f"{_prog()}: error: unknown command {argv[0]!r} (commands: {', '.join(COMMANDS)}; "
                         f"'{_prog()} --help' lists them)\n")
        return 2
    if not argv or (argv[0] not in COMMANDS and argv[0] not in ("-h", "--help")):
        argv.insert(0, "serve")
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if getattr(args, "_unavailable", None):
            parser.error(f"command {args._unavailable!r} is not available in this build")
        if argv[0] != "serve":
            signals.restore()  # raises the interrupt noted meanwhile, if any
        return int(args._run(args) or 0)
    except KeyboardInterrupt as exc:
        what = "terminated (SIGTERM)" if isinstance(exc, signals.Terminated) else "interrupted"
        sys.stderr.write(f"{_prog()}: {what}\n")
        return 130
    finally:
        if not exiting:
            signals.reinstate(previous)


def cli() -> int:
    """The program's entry (``python -m server``, the ``facerelay`` script): :func:`main` for a
    process about to exit, so the signal handling it set up stays to the end (a stopped server
    ignores a second SIGTERM through the interpreter's exit, instead of dying of it)."""
    return main(exiting=True)


if __name__ == "__main__":
    sys.exit(cli())
