"""``python -m server [serve]``: run the live server (see docs/server.md)."""

from __future__ import annotations

import argparse
import logging
import sys

from server.config import SettingsError, add_arguments as _add_settings_arguments, settings_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Run the live FaceRelay server: track the source's face and stream frames over WebSocket "
        "(binary msgpack, also serves the preview page over HTTP) and UDP, as PROTOCOL.md specifies. "
        "Every option can also be set in the environment (FACERELAY_<NAME>) or a TOML file (--config)."
    )
    _add_settings_arguments(parser)


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )
    logging.getLogger("websockets").setLevel(max(logging.WARNING, logging.getLogger().level))


def run(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
    except SettingsError as exc:
        sys.stderr.write(f"python -m server: {exc}\n")
        return 2
    setup_logging(settings.log_level)
    from server.app import run as run_server

    return run_server(settings)
