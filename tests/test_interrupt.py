"""A Ctrl-C that lands in a clean-up callback is not lost (softpcc.interrupt).

The CI failure this guards against: SIGINT arrived while the driver ran one of
Dask's weak-reference callbacks; Python printed "Exception ignored in" and the
sweep ran to its end with status 0.
"""

import os
import signal
import weakref

import pytest

from softpcc import interrupt

# the swallowed KeyboardInterrupt is the point: pytest reports it as unraisable
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


class _Thing:
    pass


def _sigint_inside_a_weakref_callback():
    """Deliver SIGINT while Python runs a weak reference's callback (whose exceptions it drops)."""
    thing = _Thing()
    ref = weakref.ref(thing, lambda _: os.kill(os.getpid(), signal.SIGINT))
    del thing  # the callback runs now; the handler runs inside it
    return ref


def test_the_default_handler_loses_it():
    """The premise: with Python's own handler the KeyboardInterrupt is swallowed."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        _sigint_inside_a_weakref_callback()  # no exception reaches here
    finally:
        signal.signal(signal.SIGINT, old)


def test_a_swallowed_ctrl_c_is_recorded_and_raised_at_the_next_check(monkeypatch):
    import sys

    monkeypatch.setattr(sys, "unraisablehook", sys.unraisablehook)  # restored after the test
    old = signal.getsignal(signal.SIGINT)
    try:
        interrupt.install()
        interrupt.check()  # nothing yet
        assert not interrupt.interrupted()
        _sigint_inside_a_weakref_callback()
        assert interrupt.interrupted()
        with pytest.raises(KeyboardInterrupt):
            interrupt.check()
        interrupt.install()  # a new command starts clean
        assert not interrupt.interrupted()
    finally:
        signal.signal(signal.SIGINT, old)


def test_the_command_line_ends_130_when_its_command_swallowed_it(monkeypatch, capsys):
    """Status 130 and the one line, without the "Exception ignored" report (the CI failure's stderr)."""
    import sys

    from softpcc import cli

    monkeypatch.setattr(sys, "unraisablehook", sys.__unraisablehook__)  # restored after the test

    old = signal.getsignal(signal.SIGINT)

    def swallowing(args):
        _sigint_inside_a_weakref_callback()
        return 0

    real = cli.build_parser
    monkeypatch.setattr(cli, "build_parser", lambda: _with_func(real(), swallowing))
    try:
        assert cli.main(["check", "x"]) == cli.EXIT_INTERRUPT
    finally:
        signal.signal(signal.SIGINT, old)
    assert capsys.readouterr().err == "softpcc: interrupted\n"


def _with_func(parser, func):
    parse = parser.parse_args
    parser.parse_args = lambda argv: (lambda ns: (setattr(ns, "func", func), ns)[1])(parse(argv))
    return parser
