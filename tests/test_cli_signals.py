"""Ctrl-C / SIGTERM while `python -m server` starts up (server/cli/signals.py).

Before: a signal inside the start-up imports gave a KeyboardInterrupt traceback (or, inside a class
being built, a RuntimeError), and SIGTERM killed the process with no word.  The signal is sent
from inside the command's first import here, so it lands mid-import every time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from server.cli import signals

ROOT = Path(__file__).resolve().parent.parent

SEND_DURING_IMPORT = """
import importlib, os, signal, sys
import server.__main__ as m
sig = getattr(signal, sys.argv[1])
real = importlib.import_module
sent = []
def import_module(name, *a, **k):
    if not sent:
        sent.append(1)
        os.kill(os.getpid(), sig)
    return real(name, *a, **k)
m.importlib.import_module = import_module
sys.argv = ["server", *sys.argv[2:]]
sys.exit(m.main())
"""


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", SEND_DURING_IMPORT, *args], capture_output=True, text=True,
                          timeout=60, cwd=str(ROOT))


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_the_server_stops_cleanly_when_signalled_while_starting(sig: str) -> None:
    out = _run(sig, "serve", "--source", "synthetic", "--ws-port", "0", "--udp-port", "0")
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr
    assert "interrupted during start-up: stopping" in out.stderr and "server: stopped" in out.stderr


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_other_commands_exit_130_when_signalled_while_starting(sig: str, tmp_path: Path) -> None:
    out = _run(sig, "takes", "list", str(tmp_path))
    assert out.returncode == 130 and "Traceback" not in out.stderr
    assert out.stderr.strip().endswith("terminated (SIGTERM)" if sig == "SIGTERM" else "interrupted")


def test_defer_notes_one_signal_and_a_second_one_interrupts() -> None:
    old = signals.defer()
    try:
        os.kill(os.getpid(), signal.SIGINT)  # noted, not raised
        assert signals.pending() == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)  # the user insists
    finally:
        signals.reinstate(old)
    assert signal.getsignal(signal.SIGINT) is old[0]  # type: ignore[index]


def test_the_server_run_in_process_gives_sigterm_back_to_its_caller() -> None:
    """``python -m server`` leaves SIGTERM ignored once stopped (test_server_process.py, repeated
    SIGTERMs); a program that runs the server in-process gets its own handler back instead."""
    import asyncio

    from server.app import serve
    from server.config import load_settings

    def mine(signum: int, frame: object) -> None:  # pragma: no cover - never called
        pass

    old = signal.signal(signal.SIGTERM, mine)
    try:
        settings = load_settings({"source": "synthetic", "ws_port": 0, "udp_port": 0, "status_interval": 0,
                                  "tracker": "none"})
        stop = asyncio.Event()
        stop.set()  # start, then stop at once
        assert asyncio.run(serve(settings, stop=stop)) == 0
        assert signal.getsignal(signal.SIGTERM) is mine
    finally:
        signal.signal(signal.SIGTERM, old)


@pytest.mark.parametrize("exiting", [True, False])
def test_the_stopped_server_never_leaves_sigterm_at_sig_dfl_on_the_way(monkeypatch: pytest.MonkeyPatch,
                                                                      exiting: bool) -> None:
    """Taking the loop's handlers off must not pass SIGTERM through SIG_DFL even for an instant:
    blocking it protects the main thread only, and a process-directed SIGTERM then goes to any
    other thread (the executor's) and kills the process (-15 instead of exit 0). Every disposition
    SIGTERM is given on the way is recorded (asyncio's own calls included)."""
    import asyncio

    def mine(signum: int, frame: object) -> None:  # pragma: no cover - never called
        pass

    old = signal.signal(signal.SIGTERM, mine)
    real = signal.signal
    seen: list[object] = []

    def recording(sig: int, handler: object) -> object:
        if sig == signal.SIGTERM:
            seen.append(handler)
        return real(sig, handler)  # type: ignore[arg-type]

    loop = asyncio.new_event_loop()
    try:
        loop.add_signal_handler(signal.SIGINT, lambda: None)
        loop.add_signal_handler(signal.SIGTERM, lambda: None)
        signals.set_exiting(exiting)
        monkeypatch.setattr(signal, "signal", recording)
        signals.stop_loop_handlers(loop, [signal.SIGINT, signal.SIGTERM], mine)
        monkeypatch.setattr(signal, "signal", real)
        want = signal.SIG_IGN if exiting else mine
        assert seen == [want], seen
        assert signal.getsignal(signal.SIGTERM) is want
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert signal.set_wakeup_fd(-1) == -1  # the loop's wake-up pipe was let go too
    finally:
        monkeypatch.setattr(signal, "signal", real)
        signals.set_exiting(False)
        loop.close()
        real(signal.SIGTERM, old)
