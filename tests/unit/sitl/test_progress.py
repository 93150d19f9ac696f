"""sitl.progress.ProgressLine: one line rewritten on a terminal, a plain line every few seconds otherwise."""

import io

from sitl.progress import ProgressLine


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_terminal_rewrites_one_line_and_blanks_a_longer_previous_one():
    stream, clock = FakeTerminal(), FakeClock()
    line = ProgressLine(stream, redraw=0.1, clock=clock)
    assert line.terminal                                  # detected from isatty()
    line.update("compiling 12 kernels")
    clock.t = 0.05
    line.update("compiling 13 kernels")                   # within the redraw interval: skipped
    clock.t = 0.2
    line.update("ready")                                  # shorter: spaces cover the rest of the old text
    line.finish()
    out = stream.getvalue()
    assert out == "\rcompiling 12 kernels" + "\rready" + " " * 15 + "\rready\n"
    assert out.count("\n") == 1                            # one line on the screen, ended at the finish


def test_terminal_message_stays_above_the_progress_line():
    stream, clock = FakeTerminal(), FakeClock()
    line = ProgressLine(stream, clock=clock)
    line.update("booting 5 s")
    line.message("Ready to arm")
    screen = stream.getvalue().split("\n")
    assert screen[0].split("\r")[-1].rstrip() == "Ready to arm"     # its own line, over the progress
    assert screen[1] == "\rbooting 5 s"                              # the progress line drawn again below


def test_not_a_terminal_writes_a_plain_line_every_few_seconds():
    stream, clock = io.StringIO(), FakeClock()             # a file or a pipe: isatty() is False
    line = ProgressLine(stream, every=5.0, clock=clock)
    assert not line.terminal
    for second in range(13):                               # an update every second for 12 s
        clock.t = float(second)
        line.update(f"t={second} s")
    line.finish("done after 12 s")
    out = stream.getvalue()
    assert "\r" not in out
    assert out.splitlines() == ["t=0 s", "t=5 s", "t=10 s", "done after 12 s"]


def test_forced_update_and_disabled_line():
    stream, clock = io.StringIO(), FakeClock()
    line = ProgressLine(stream, every=5.0, clock=clock)
    line.update("a")
    line.update("b", force=True)                           # forced: written although 0 s passed
    assert stream.getvalue().splitlines() == ["a", "b"]
    quiet = io.StringIO()
    off = ProgressLine(quiet, enabled=False, clock=clock)
    off.update("x", force=True)
    off.message("y")
    off.finish("z")
    assert quiet.getvalue() == ""


def test_run_progress_bar_into_a_file_has_no_carriage_returns(capsys):
    from sitl.runner import Progress

    bar = Progress(1000, "paper/mbno")
    for done in range(0, 1001, 100):
        bar.update(done)
    bar.update(1000, force=True)
    err = capsys.readouterr().err                           # pytest's capture is not a terminal
    assert "\r" not in err
    lines = err.splitlines()
    assert len(lines) == 2                                   # the first frame and the final one
    assert lines[-1].startswith("paper/mbno [" + "#" * 30 + "] 100.0%")
