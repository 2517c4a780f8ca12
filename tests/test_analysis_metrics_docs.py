"""docs/analysis.md's worked example: a record built by hand, with its metrics as printed."""

import contextlib
import io
import re
from pathlib import Path

DOC = Path(__file__).resolve().parent.parent / "docs" / "analysis.md"


def _block(text: str, marker: str) -> str:
    found = re.search(rf"<!-- worked-example: {marker} -->\s*```\w*\n(.*?)```", text, re.S)
    assert found, f"docs/analysis.md has no worked-example {marker} block"
    return found.group(1)


def test_worked_example_prints_what_the_docs_say():
    text = DOC.read_text(encoding="utf-8")
    code, expected = _block(text, "code"), _block(text, "output")
    out = io.StringIO()
    namespace: dict = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "docs/analysis.md", "exec"), namespace)
    assert out.getvalue() == expected
    # the compositional speaker's known values, as printed
    first = out.getvalue().split("holistic:")[0]
    for name, value in [("message_entropy", "4.000"), ("distinct_messages", "16.000"),
                        ("instantaneous_coordination", "4.000"),
                        ("signalling_information[shape]", "2.000"),
                        ("topographic_similarity", "1.000"),
                        ("positional_disentanglement", "1.000"),
                        ("bag_of_symbols_disentanglement", "1.000"),
                        ("context_independence", "1.000")]:
        assert re.search(rf"^  {re.escape(name)} +{re.escape(value)} ", first, re.M), name
    pm = namespace["pm"]  # the last speaker's: the shape only, twice
    assert pm.results["signalling_information[shape]"].value == 2.0
    assert pm.results["signalling_information[colour]"].value == 0.0
    assert pm.results["positional_disentanglement"].value == 1.0
    assert "speaker_consistency" in pm.skipped
