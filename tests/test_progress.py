"""Tests of sphere_jax/progress.py: one bar with its scalars, plain lines off a terminal."""

import io
import os

from sphere_jax import progress


class _Terminal(io.StringIO):
  def isatty(self):
    return True


def test_format_number_is_short_and_plain_where_it_can_be():
  cases = {
    1.9976650476455688: "1.998",
    0.0148138: "0.01481",
    0.000148: "0.000148",
    12345.6: "12346",  # not 1.235e+04
    -84.88: "-84.88",
    4.0524e-07: "4.05e-07",  # the end of a cosine schedule stays short
    2.0e5: "2e+05",
    0.0: "0",
    float("nan"): "nan",
  }
  assert {v: progress.format_number(v) for v in cases} == cases


def test_off_a_terminal_each_update_is_one_plain_line_and_no_bar():
  bar_stream, lines = io.StringIO(), io.StringIO()
  with progress.Progress(60, desc="train", file=bar_stream, line_file=lines) as bar:
    for done in range(1, 61):
      bar.update(1)
      if done % 20 == 0:
        bar.set_scalars(done, {"loss": 2.0 / done, "lr": 1.48e-4})
  assert bar_stream.getvalue() == ""  # no carriage-return fragments in a log file
  assert lines.getvalue().splitlines() == [
    "train 20/60: loss 0.1, lr 0.000148",
    "train 40/60: loss 0.05, lr 0.000148",
    "train 60/60: loss 0.03333, lr 0.000148",
  ]


def test_on_a_terminal_the_scalars_ride_on_the_bar():
  terminal, lines = _Terminal(), io.StringIO()
  with progress.Progress(10, initial=4, desc="train", file=terminal, line_file=lines) as bar:
    bar.update(2)
    bar.set_scalars(6, {"loss": 1.25})
  drawn = terminal.getvalue()
  assert "train" in drawn and "6/10" in drawn and "loss=1.250" in drawn
  assert lines.getvalue() == ""


def test_disabled_shows_nothing_and_track_yields_every_item():
  terminal, lines = _Terminal(), io.StringIO()
  bar = progress.Progress(3, enabled=False, file=terminal, line_file=lines)
  bar.update(3)
  bar.set_scalars(3, {"loss": 1.0})
  bar.close()
  assert terminal.getvalue() == lines.getvalue() == ""
  assert list(progress.track(iter("abc"), total=3, enabled=False)) == ["a", "b", "c"]
  assert list(progress.track([1, 2], enabled=False)) == [1, 2]


def test_a_terminal_of_unknown_size_still_shows_the_bar():
  # A fresh pseudo-terminal reports 0 x 0 (as `docker run -t` or `script` give), where tqdm's
  # own sizing would hide the bar.
  master, slave = os.openpty()
  with os.fdopen(slave, "w") as terminal:
    assert terminal.isatty() and os.get_terminal_size(terminal.fileno()).columns == 0
    with progress.Progress(4, desc="train", file=terminal, line_file=io.StringIO()) as bar:
      bar.update(2)
      bar.set_scalars(2, {"loss": 0.5})
    terminal.flush()
    drawn = os.read(master, 65536).decode()
  os.close(master)
  assert "train" in drawn and "2/4" in drawn and "loss=0.5" in drawn


def test_a_reporter_draws_done_total_callbacks_as_plain_lines_with_the_rate(capsys, monkeypatch):
  clock = iter([10.0, 11.0, 12.0, 13.0, 14.0])  # the first report after 10 s of start-up
  monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
  reporter = progress.Reporter("synthetic", "image", every=2)
  for done in range(1, 6):
    reporter(done, 5)
  reporter.close()
  out, err = capsys.readouterr()
  # One unit a second since the first report; every 2nd report and the last.
  assert out.splitlines() == [
    "synthetic 2/5: images/s 1.000",
    "synthetic 4/5: images/s 1.000",
    "synthetic 5/5: images/s 1.000",
  ]
  assert err == "" and reporter.started == 10.0


def test_no_tool_writes_carriage_returns_but_the_progress_bar():
  """A redrawn line (`print("\\r...", end="")`) in a log file is a run of fragments: progress
  goes through sphere_jax/progress.py, which draws a bar only on a terminal. Finds every
  print(...) or .write(...) whose arguments hold a string with a carriage return."""
  import ast
  import pathlib

  repo = pathlib.Path(__file__).resolve().parent.parent
  files = [*repo.glob("*.py"), *(repo / "sphere_jax").rglob("*.py")]
  files += [*(repo / "benchmarks").glob("*.py"), *(repo / "scripts").glob("*.py")]
  assert len(files) > 50
  found = []
  for path in files:
    if path == repo / "sphere_jax" / "progress.py":
      continue
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
      func = getattr(node, "func", None)
      name = getattr(func, "id", None) or getattr(func, "attr", None)
      if isinstance(node, ast.Call) and name in ("print", "write"):
        strings = [n.value for a in node.args for n in ast.walk(a) if isinstance(n, ast.Constant)]
        if any(isinstance(v, str) and "\r" in v for v in strings):
          found.append(f"{path.relative_to(repo)}:{node.lineno}")
  assert found == []
