"""Ctrl-C and SIGTERM while a command starts up.

An interrupt that lands inside an import raises wherever it lands: as a traceback, or wrapped in
another error when it hits a class being built (``RuntimeError: Error calling __set_name__``).  So
``python -m server`` *defers* both signals from its first line until the command can handle them:
the first one is noted (a second one interrupts at once, to force the exit), then

* the live server, once its own handlers are installed, stops at once if one was noted (a clean
  stop, exit 0, as for a signal later on);
* the other commands get Python's usual Ctrl-C (``KeyboardInterrupt``; SIGTERM alike) back as
  soon as their modules are imported, and exit 130 if one was noted meanwhile.
"""

from __future__ import annotations

import signal
import threading
from typing import Any

_pending: list[int] = []
#: the process exits when the command returns (set by ``server.__main__.cli``): the live server
#: then leaves SIGTERM ignored to the end (:func:`stop_loop_handlers`)
_exiting: list[bool] = [False]


def set_exiting(value: bool = True) -> None:
    """Tell the live server whether the process exits once the command returns."""
    _exiting[0] = value


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is."""


def _note(signum: int, frame: Any) -> None:
    if _pending:  # a second interrupt while deferred: the user insists
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
    _pending.append(signum)


def _terminate(signum: int, frame: Any) -> None:
    raise Terminated()


def stop_loop_handlers(loop: Any, installed: list[int], previous: Any = None) -> None:
    """Take the live server's signal handlers (``loop.add_signal_handler`` for the signals in
    ``installed``) off its event loop, SIGTERM without ever meeting SIG_DFL on the way:

    * when the process exits after the command (:func:`set_exiting`, ``python -m server``):
      SIGTERM is left *ignored* to the end.  The server has stopped, so a SIGTERM during the rest
      of the teardown (asyncio's clean-up, the executor's threads, the interpreter's exit) asks
      for what is already happening; a supervisor or user that sends it twice gets the clean
      exit 0, not "killed by SIGTERM" (-15).  A plain ignore, not a Python handler, because the
      interpreter's exit resets Python handlers to SIG_DFL;
    * otherwise (a program running the server in-process): ``previous`` is put back, the handler
      from before the server started (None: SIG_DFL).

    ``loop.remove_signal_handler`` would set SIG_DFL first, and blocking SIGTERM around that
    protects the main thread only: a process-directed SIGTERM goes to any thread that does not
    block it (the tracker's executor, a camera reader), and in that instant it killed the process
    (``tests/test_server_process.py``, one clean-checkout run in many).  So SIGTERM's disposition
    goes straight from the loop's handler to the next one, and the loop's own entry is dropped
    without its SIG_DFL (asyncio's ``_signal_handlers`` table; without such a table, the public
    call and the disposition set right after it).  Ctrl-C keeps Python's default either way: a
    second Ctrl-C still breaks a teardown that hangs.  (``loop.add_signal_handler`` works on the
    main thread only, so with any handler installed this runs there.)"""
    if not installed:
        return
    term = signal.SIGTERM in installed
    mask = hasattr(signal, "pthread_sigmask")
    after = signal.SIG_IGN if _exiting[0] else (signal.SIG_DFL if previous is None else previous)
    if mask:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        table = getattr(loop, "_signal_handlers", None)
        if term and isinstance(table, dict) and signal.SIGTERM in table:
            signal.signal(signal.SIGTERM, after)
            del table[signal.SIGTERM]
            term = False
        for sig in installed:
            if sig != signal.SIGTERM:
                loop.remove_signal_handler(sig)
        if term:
            loop.remove_signal_handler(signal.SIGTERM)
            signal.signal(signal.SIGTERM, after)
        if isinstance(table, dict) and not table:
            signal.set_wakeup_fd(-1)  # (what asyncio does when its last handler goes)
    finally:
        if mask:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})


def defer() -> tuple[Any, Any] | None:
    """Note SIGINT / SIGTERM instead of acting on them (main thread only; a no-op elsewhere).
    Returns the previous handlers, for :func:`reinstate` (None off the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    _pending.clear()
    old = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    signal.signal(signal.SIGINT, _note)
    signal.signal(signal.SIGTERM, _note)
    return old


def reinstate(old: tuple[Any, Any] | None) -> None:
    """Put back the handlers :func:`defer` replaced (a program calling ``main()`` in-process)."""
    if old is not None and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])


def pending() -> int | None:
    """The signal noted while deferred (None if none)."""
    return _pending[0] if _pending else None


def restore() -> None:
    """Back to raising: KeyboardInterrupt for SIGINT, :class:`Terminated` for SIGTERM; the signal
    noted while deferred, if any, is raised now."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, _terminate)
    if _pending:
        raise Terminated() if _pending[0] == signal.SIGTERM else KeyboardInterrupt()
