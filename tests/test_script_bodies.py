"""Every shell script's body is one brace group ending in ``exit``: bash reads a script as
it runs it, so a long job (hours of a queue's stage) whose file is edited under it would
go on from a byte offset into the new text. A brace group is read whole before it runs."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted([*(ROOT / "scripts").glob("*.sh"), *(ROOT / "tools").glob("*.sh")])


def test_every_script_runs_as_one_group() -> None:
    assert SCRIPTS
    for path in SCRIPTS:
        lines = [line for line in path.read_text().splitlines() if line.strip()]
        start = next(i for i, line in enumerate(lines) if line.startswith("set -euo pipefail"))
        assert lines[start - 1] == "{", f"{path.name}: the body does not open with '{{'"
        assert lines[-2:] == ["exit", "}"], f"{path.name}: the body does not end in exit }}"


def _run_self_editing(tmp_path: Path, grouped: bool) -> subprocess.CompletedProcess[str]:
    """A script that rewrites itself mid-way, as an edit of a long job's file would: the
    new text has other commands at the byte offset where the running instance is."""
    script, edit = tmp_path / "job.sh", tmp_path / "edit.py"
    open_, close = ("{\n", "exit\n}\n") if grouped else ("", "")
    head = f"#!/usr/bin/env bash\n{open_}set -euo pipefail\npython3 {edit}\n"
    script.write_text(head + "echo first\necho second\n" + close)
    new = "#" * (len(head) - 1) + "\necho edited; exit 3\n"
    edit.write_text(f"from pathlib import Path\nPath({str(script)!r}).write_text({new!r})\n")
    return subprocess.run(["bash", str(script)], capture_output=True, text=True)


def test_a_grouped_script_is_not_derailed_by_an_edit(tmp_path: Path) -> None:
    """The convention's point: the running instance of a grouped script does what it read
    at its start; an ungrouped one runs the edited text from its offset."""
    derailed = _run_self_editing(tmp_path, grouped=False)
    assert (derailed.returncode, derailed.stdout.split()) == (3, ["edited"])
    kept = _run_self_editing(tmp_path, grouped=True)
    assert (kept.returncode, kept.stdout.split()) == (0, ["first", "second"]), kept.stderr
