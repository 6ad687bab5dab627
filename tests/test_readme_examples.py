"""tools/readme_examples.py: the README's examples are run against the shipped registry
and show what they print now."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tools import readme_examples as rx

ROOT = Path(__file__).resolve().parent.parent

SYNTHETIC = """# a page

<!-- example: py-console -->
```python
print("hello")
```

```console
old output
```

<!-- example: py-comments keep=2 -->
```python
x = 1  # a comment in the code stays
print(x)
# 2
```

```python
print("an example without a mark is left alone")
```

<!-- example: shell round=1 -->
```console
$ cat in.json
{"a": [1.25, 2]}
$ curl -s localhost:8000/x \\
    -d '{"b":
         1}'
{"answer": 1}

$ echo done
done
```
"""


def test_marked_blocks_and_where_their_output_goes() -> None:
    lines = SYNTHETIC.split("\n")
    found = {ex.name: ex for ex in rx.find(lines)}
    assert list(found) == ["py-console", "py-comments", "shell"]
    a, b, c = found["py-console"], found["py-comments"], found["shell"]
    assert a.code == ['print("hello")'] and lines[a.out_at : a.out_at + a.out_len] == ["old output"]
    assert b.comments and b.options == {"keep": "2"}
    assert b.code == ["x = 1  # a comment in the code stays", "print(x)"]
    assert lines[b.out_at : b.out_at + b.out_len] == ["# 2"]
    # a command goes on after a backslash and inside an open quote
    cmds = [(cmd[0], len(cmd), out, blanks) for cmd, out, blanks in c.items]
    assert cmds == [
        ("$ cat in.json", 1, ['{"a": [1.25, 2]}'], 0),
        ("$ curl -s localhost:8000/x \\", 3, ['{"answer": 1}'], 1),
        ("$ echo done", 1, ["done"], 0),
    ]
    assert c.options == {"round": "1"}
    with pytest.raises(ValueError, match="example bad is not followed by a block"):
        rx.find(["<!-- example: bad -->", "text"])
    with pytest.raises(ValueError, match="no console block or # comments"):
        rx.find(["<!-- example: mute -->", "```python", "print(1)", "```"])


def test_json_is_cut_rounded_and_laid_out_as_asked() -> None:
    text = '{"samples": [[1.23456, 2.5], [3.0, 4.0], [5.0, 6.0]], "id": "x"}'
    assert rx.shape_json(text, {}) == text  # no options: as the service wrote it
    assert rx.shape_json(text, {"keep": "2", "round": "1"}) == (
        '{"samples":[[1.2,2.5],[3.0,4.0],"..."],"id":"x"}'
    )
    assert rx.shape_json("not json", {"keep": "2"}) == "not json"
    assert rx.shape_json('{"a": [1]}', {"indent": "1"}) == '{\n "a": [\n  1\n ]\n}'


def test_outputs_agree_within_the_digits_shown_and_never_in_text() -> None:
    shown = ["r06-student-k2 [[2.0464292, 0.05567186]] 1.97 480"]
    assert rx.same(shown, ["r06-student-k2 [[2.0464800, 0.05567186]] 1.97 480"])  # 5e-5
    assert not rx.same(shown, ["r06-student-k2 [[2.0466, 0.05567186]] 1.97 480"])  # 2e-4
    assert rx.same(shown, ["r06-student-k2 [[2.0464292, 0.05567186]] 1.98 480"])  # last digit
    assert not rx.same(shown, ["r06-student-k2 [[2.0464292, 0.05567186]] 1.99 480"])
    assert not rx.same(shown, ["r05-student-k4 [[2.0464292, 0.05567186]] 1.97 480"])
    assert not rx.same(shown, ["r06-student-k2 [[2.0464292, 0.05567186]] 1.97 481"])
    assert not rx.same(shown, ["r06-teacher-k2 [[2.0464292, 0.05567186]] 1.97 480"])
    assert rx.same(["[ 3.1795256e+00  2.0956996e-04]"], ["[ 3.1795300e+00  2.0950000e-04]"])
    # volatile: the text alone
    assert rx.same(["needs about 14.05 s"], ["needs about 9.2 s"], volatile=True)
    assert not rx.same(["needs about 14.05 s"], ["takes about 9.2 s"], volatile=True)


@pytest.mark.skipif(shutil.which("curl") is None, reason="the console examples call curl")
def test_the_readme_shows_what_its_examples_print_against_the_shipped_registry() -> None:
    """Every marked example of the README run against registry/ prints what the README
    shows; one shown number made stale is found, named and rewritten to the real one."""
    lines = (ROOT / "README.md").read_text().split("\n")
    examples = {ex.name: ex for ex in rx.find(lines)}
    assert {"client", "two-models", "rest-predict", "grpc", "v2-client"} <= set(examples)
    grpc = examples["grpc"]
    stale = list(lines)
    at = grpc.out_at + 1
    assert stale[at].startswith("# [1.")
    stale[at] = stale[at].replace("# [1.", "# [3.", 1)
    new, changed = rx.update(stale, ROOT / "registry", report=lambda _: None)
    assert changed == ["grpc"]
    assert new == lines


def test_a_readme_edited_while_its_examples_run_is_not_overwritten(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    """The examples run for minutes; an edit meanwhile (a session's, a checkout's) would be
    lost to the rewrite of the page as it was read: it is refused, the edit kept."""
    page = tmp_path / "README.md"
    page.write_text(SYNTHETIC)

    def update(lines: list[str], registry: Path, **_: object) -> tuple[list[str], list[str]]:
        page.write_text(SYNTHETIC + "\nan edit\n")  # made while the examples ran
        return ["rewritten"], ["py-console"]

    monkeypatch.setattr(rx, "update", update)
    assert rx.main(["--readme", str(page), "--registry", str(tmp_path)]) == 1
    assert page.read_text().endswith("an edit\n")
    assert "changed while the examples ran" in capsys.readouterr().out
    # unchanged meanwhile: rewritten
    monkeypatch.setattr(rx, "update", lambda lines, registry, **_: (["rewritten"], []))
    assert rx.main(["--readme", str(page), "--registry", str(tmp_path)]) == 0
    assert page.read_text() == "rewritten"
