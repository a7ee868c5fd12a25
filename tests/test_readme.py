"""The README stays true: its topic table is the contract's, and .ci/run calls its test command."""

from pathlib import Path

from sim_bridge.topics import markdown_table

ROOT = Path(__file__).resolve().parents[1]


def test_readme_topic_table_is_the_contract():
    text = (ROOT / "README.md").read_text()
    begin = text.index("\n", text.index("<!-- topics:begin")) + 1
    end = text.index("<!-- topics:end -->")
    assert text[begin:end].strip() == markdown_table().strip()


def test_ci_runs_the_readme_test_command():
    ci = [ln for ln in (ROOT / ".ci" / "run").read_text().splitlines() if ln and not ln.startswith(("#", "set", "cd"))]
    assert ci == ["./run-tests"]
    assert "./run-tests" in (ROOT / "README.md").read_text()
