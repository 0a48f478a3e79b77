"""Ctrl-C for the command line: one line, exit status 130, no partial output, at any moment.

A Python-level ``KeyboardInterrupt`` arrives only between bytecodes of the main thread, so
it can land inside JAX's compilation, a progress bar's thread, a callback (where it is
printed and swallowed) or interpreter shutdown. Instead the signal is taken at C level: a
wake-up file descriptor (:func:`signal.set_wakeup_fd`) is written the moment SIGINT arrives,
and a watcher thread removes the unfinished outputs (:func:`afrjax.io.interrupt_command`, :func:`afrjax.io.remove_partial`),
prints ``afrjax: interrupted`` and ends the process with status 130 (``os._exit``: no
teardown of XLA that could crash); a signal after the command has finished (its outputs
complete) ends nothing. The Python-level handler does nothing.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading

_STOP = b"\x00"
_INTERRUPTING = threading.Event()  # set the moment the watcher takes over
_RELEASED = threading.Event()  # set when the watcher lets the command go on (it had finished)


def yield_to_interrupt() -> None:
    """In the main thread: if an interrupt is being handled, wait for the watcher to end the
    process (an error caused by its removal of the outputs must not print a second line),
    or to let the command go on because it had finished (its outputs complete)."""
    if _INTERRUPTING.is_set() and threading.current_thread() is threading.main_thread():
        _RELEASED.wait()


def _flush_stdout() -> None:
    t = threading.Thread(target=lambda: sys.stdout.flush(), daemon=True)
    t.start()
    t.join(0.5)  # never hang on a blocked pipe


def _interrupted() -> None:
    from ..io import interrupt_command, remove_partial

    _RELEASED.clear()
    _INTERRUPTING.set()
    if not interrupt_command():  # the command has finished: its outputs are complete
        _INTERRUPTING.clear()
        _RELEASED.set()
        return
    remove_partial()
    _flush_stdout()
    bar = "tqdm" in sys.modules and bool(getattr(sys.modules["tqdm"].tqdm, "_instances", None))
    os.write(2, (b"\n" if bar else b"") + b"afrjax: interrupted\n")
    os._exit(130)


def _watch(fd: int) -> None:
    while True:
        try:
            data = os.read(fd, 64)
        except OSError:
            return
        if not data or _STOP in data:
            return
        if bytes([signal.SIGINT]) in data:
            _interrupted()


@contextlib.contextmanager
def interrupts_end_the_process():
    """Within the block, SIGINT ends the process as described above (main thread only;
    elsewhere, e.g. a command run in a worker thread, a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    r, w = os.pipe()
    os.set_blocking(w, False)
    try:
        old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except ValueError:
        os.close(r)
        os.close(w)
        yield
        return
    old_handler = signal.signal(signal.SIGINT, lambda signum, frame: None)
    watcher = threading.Thread(target=_watch, args=(r,), name="afrjax-sigint", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        yield_to_interrupt()
        signal.signal(signal.SIGINT, old_handler)
        signal.set_wakeup_fd(old_fd)
        os.write(w, _STOP)
        watcher.join(1.0)
        os.close(w)
        os.close(r)
