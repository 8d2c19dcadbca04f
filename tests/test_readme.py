"""The README's Quickstart: exactly two commands, the ones CI and users run."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def block_after(text: str, marker: str) -> list[str]:
    match = re.search(rf"<!-- {marker} -->\s*```\n(.*?)```", text, re.S)
    assert match, f"no code block under <!-- {marker} -->"
    return [line for line in match.group(1).splitlines() if line.strip()]


def test_quickstart_has_the_two_commands():
    text = (ROOT / "README.md").read_text()
    quickstart = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    assert quickstart.count("```") == 4  # two code blocks, nothing else to run
    run, test = block_after(text, "run-command"), block_after(text, "test-command")
    assert len(run) == 1 and len(test) == 1
    assert run[0].endswith("-m aec_dist.launch") and "pip install -e ." in run[0]
    assert test[0].endswith("-m pytest") and 'pip install -e ".[test]"' in test[0]
    assert "<!-- test-command -->" in (ROOT / ".ci" / "run").read_text()  # CI runs exactly this block


def test_every_fault_in_the_matrix_names_a_test_that_exists():
    text = (ROOT / "README.md").read_text()
    table = text.split("**Faults.**", 1)[1].split("\n\n", 2)[1]
    rows = [line for line in table.splitlines() if line.startswith("| ") and "`" in line.rsplit("|", 2)[1]]
    assert len(rows) >= 12
    for row in rows:
        for module, name in re.findall(r"`([\w/]+\.py)(?:::(\w+))?`", row.rsplit("|", 2)[1]):
            source = (ROOT / "tests" / module).read_text()
            assert name is None or name == "" or f"def {name}(" in source, (module, name)
