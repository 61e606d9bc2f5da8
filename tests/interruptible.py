"""The ``compcal`` command as a child process that Ctrl-C (SIGINT) stops, wherever the tests run.

A shell's background job (``pytest ... &``, as CI scripts and editors may start it) ignores SIGINT
and its children inherit that, so a plain ``python -m compcal_gpu.cli`` child would run on through
the tests' SIGINT; the child takes Python's own handler back, as a foreground command has it."""
import sys

_MAIN = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
         "from compcal_gpu.cli import main; sys.exit(main())")


def compcal_command(*args) -> list:
    """argv for a child ``compcal ARGS...``."""
    return [sys.executable, "-c", _MAIN, *map(str, args)]
