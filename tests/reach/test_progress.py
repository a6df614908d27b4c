"""reach.progress: the pacing and line writing that star train, star sweep and verify batch share."""
import io
import math

from reach.progress import Pacer, eta_text


class _Stream(io.StringIO):
    def __init__(self, tty: bool):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


def test_plain_lines_come_every_every_s_and_the_first_call_starts_the_interval():
    now = [0.0]
    p = Pacer(every_s=10.0, stream=_Stream(False), clock=lambda: now[0])
    due = []
    for t in (0.0, 5.0, 9.9, 10.0, 15.0, 20.5):
        now[0] = t
        due.append(p.due())
    assert due == [False, False, False, True, False, True]
    assert p.due(force=True)  # forced: at once, and the interval restarts
    now[0] = 25.0
    assert not p.due()


def test_restart_starts_the_interval_before_the_first_call():
    now = [3.0]
    p = Pacer(every_s=10.0, stream=_Stream(False), clock=lambda: now[0])
    p.restart()
    now[0] = 13.0
    assert p.due()


def test_a_terminal_is_rewritten_at_most_once_a_second_and_its_live_line_is_ended():
    now = [0.0]
    tty = _Stream(True)
    p = Pacer(every_s=10.0, stream=tty, clock=lambda: now[0])
    p.restart()
    now[0] = 0.5
    assert not p.due()
    now[0] = 1.0
    assert p.due()
    p.write_line("a")
    p.write_line("b")
    p.end_line()
    p.end_line()  # nothing left open: no second newline
    assert tty.getvalue() == "\ra   \rb   \n"


def test_plain_lines_end_in_a_newline_and_need_no_ending():
    log = _Stream(False)
    p = Pacer(stream=log)
    p.write_line("a")
    p.end_line()
    assert log.getvalue() == "a\n"
    assert Pacer(stream=_Stream(False), terminal=True).tty()  # `terminal` overrides the stream


def test_eta_text():
    assert eta_text(0) == "00:00:00"
    assert eta_text(3 * 3600 + 4 * 60 + 5.9) == "03:04:05"
    assert eta_text(86_400 + 3 * 3600 + 4 * 60 + 5) == "1d03:04:05"
    assert eta_text(math.inf) == eta_text(math.nan) == "?"
