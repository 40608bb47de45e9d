"""The CLI's progress bar: stderr only, quiet where asked, one line redrawn on a terminal."""

from __future__ import annotations

import io

from posetrail.progress import Progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_batch_bar_into_a_pipe_prints_plain_lines() -> None:
    pipe = io.StringIO()
    bar = Progress(3, stream=pipe, interval_s=0.0)
    bar.advance(parts=10, skipped=True)
    bar.advance(parts=5, failed=True)
    bar.advance(parts=7)
    bar.close()
    lines = pipe.getvalue().splitlines()
    assert len(lines) == 3 and "\r" not in pipe.getvalue()
    assert lines[0].startswith("[========>") and "1/3 logs  1 skipped  10 parts" in lines[0]
    assert "ETA" in lines[0] and "ETA" not in lines[-1]
    assert "3/3 logs  1 skipped  1 failed  22 parts" in lines[-1]
    assert "logs/s" in lines[-1] and "parts/s" in lines[-1]


def test_pipe_lines_are_throttled_but_the_last_is_always_shown() -> None:
    pipe = io.StringIO()
    bar = Progress(50, stream=pipe)  # a pipe: the first, one every 5 s, the final one
    for _ in range(50):
        bar.advance(parts=1)
    first, last = pipe.getvalue().splitlines()
    assert "1/50 logs  1 parts" in first and "50/50 logs  50 parts" in last


def test_a_terminal_gets_one_line_redrawn_in_place() -> None:
    tty = _Tty()
    bar = Progress(2, stream=tty, interval_s=0.0)
    bar.advance(parts=1)
    assert tty.getvalue().startswith("\r\x1b[2K[") and not tty.getvalue().endswith("\n")
    bar.break_line()  # a message may follow on its own line
    assert tty.getvalue().endswith("\n")
    bar.advance(parts=1)
    bar.close()
    text = tty.getvalue()
    assert text.count("\n") == 2 and text.endswith("\n")  # the finished line is ended
    assert text.rsplit("\r\x1b[2K", 1)[1].startswith("[========================] 2/2 logs")


def test_close_finishes_a_line_left_open_by_an_early_stop() -> None:
    tty = _Tty()
    with Progress(5, stream=tty, interval_s=0.0) as bar:
        bar.advance()
    assert tty.getvalue().endswith("\n") and "1/5 logs" in tty.getvalue()
    untouched = _Tty()
    Progress(5, stream=untouched).close()  # nothing drawn: nothing to finish
    assert untouched.getvalue() == ""


def test_disabled_and_tty_only_bars_stay_quiet() -> None:
    for stream, kwargs in (
        (_Tty(), {"enabled": False}),  # --no-progress
        (io.StringIO(), {"tty_only": True}),  # not a terminal
    ):
        with Progress(2, stream=stream, interval_s=0.0, **kwargs) as bar:
            bar.step("stage")
            bar.advance()
            bar.advance()
        assert stream.getvalue() == ""


def test_step_counter_with_a_label_and_a_delay() -> None:
    tty = _Tty()
    with Progress(4, unit="charts", parts=False, stream=tty, tty_only=True, delay_s=60.0) as bar:
        for k in range(4):
            bar.step(f"SPC F{k}")
            bar.advance()
    assert tty.getvalue() == ""  # quicker than the delay: nothing at all
    with Progress(4, unit="charts", parts=False, stream=tty, tty_only=True, interval_s=0.0) as bar:
        bar.step("SPC F1 px")
        bar.advance()
    text = tty.getvalue()
    assert "1/4 charts" in text and "charts/s" in text and "SPC F1 px" in text
    assert "parts" not in text and text.endswith("\n")
