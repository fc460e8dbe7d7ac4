"""The README's embedding example: its loop carries on past every project error, and prints readable numbers."""
import re
from pathlib import Path

import pishgu_edge
from pishgu_edge import InputError, ModelError

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def _embedding_block():
    return next(b for b in BLOCKS if ".stream(" in b and ".update(" in b)


def test_the_stream_loop_carries_on_past_every_project_error(monkeypatch, capsys):
    real = pishgu_edge.Predictor
    failures = {10: InputError("a bad detection"), 20: ModelError("a model that failed")}

    class FailingStream:  # the real stream, failing at two chosen frames as a tracker or a model might
        def __init__(self, stream):
            self.stream, self.calls = stream, 0

        def update(self, timestamp, detections):
            self.calls += 1
            if self.calls - 1 in failures:
                raise failures[self.calls - 1]
            return self.stream.update(timestamp, detections)

    class Wrapped(real):
        def stream(self, **options):
            return FailingStream(super().stream(**options))

    monkeypatch.setattr(pishgu_edge, "Predictor", Wrapped, raising=False)
    exec(compile(_embedding_block(), "README embedding example", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "a bad detection" in out and "a model that failed" in out  # reported, and the loop went on
    assert "at t=4.8 s:" in out  # to the end of the video


def test_the_example_prints_rounded_numbers_not_float32_noise(capsys):
    exec(compile(_embedding_block(), "README embedding example", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "at t=4.8 s:" in out
    assert not re.search(r"\d\.\d{5,}", out), out  # e.g. 11.109999656677246
