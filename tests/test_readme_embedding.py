"""The README's embedding example and the documentation issue 10 asked for."""
import re
from pathlib import Path

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def _embedding_block():
    return next(b for b in BLOCKS if "predictor.stream(" in b)


def test_the_stream_loop_catches_every_project_error():
    block = _embedding_block()
    assert "except PishguError" in block and "except InputError" not in block


def test_the_example_prints_rounded_numbers_not_float32_noise(capsys):
    exec(compile(_embedding_block(), "README embedding example", "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    assert "at t=4.8 s:" in out
    assert not re.search(r"\d\.\d{5,}", out), out  # e.g. 11.109999656677246


def test_readme_documents_the_new_behaviour():
    for phrase in ("One bad track never blanks a frame", "result.restarted", "retime=True", "result.coasting",
                   "--homography H.txt", "pishgu_edge.geometry.Homography", "per-file breakdown", "--allow-mismatch",
                   "### Untrusted models", "no code from the file", "--frame-step auto", "--max-speed"):
        assert phrase in README, phrase
