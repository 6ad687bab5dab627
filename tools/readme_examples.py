"""The README's examples run against a real service, and the output they show rewritten.

``python -m tools.readme_examples`` serves the shipped registry (``--registry``, default
``registry/``; the service's default settings on free local ports, where ``make serve``
listens on 8000 and 50051), runs every example marked in README.md and writes what each
printed in place of the output shown. ``--check`` only compares, and fails naming the
examples that differ: numbers may differ by 1e-4 or by the last digit shown (another
CPU may differ in float32's last digits), the text not at all. Run it after the shipped
registry is rebuilt (scripts/ship_full_registry.sh does).

A marked example is the fenced block after a line ``<!-- example: NAME [options] -->``:

* a ``python`` block runs as a script (from the repository root); its output replaces
  the ``console`` block right after it, or else the ``#`` comment lines that end it;
* a ``console`` block runs each ``$`` command (a trailing backslash or an open quote
  continues it) in bash, in order, in a scratch directory; its output replaces the
  lines under the command. A ``cat FILE`` command's lines are that file's content: they
  are written there first.

``localhost:8000`` and ``localhost:50051`` in an example are the served ports. Options
(for JSON a command prints): ``keep=N`` cuts every list longer than N items to N and
``"..."``; ``indent=N`` pretty-prints it; ``round=D`` rounds its floats to D decimals.
``volatile``: ``--check`` compares the output without its numbers (it holds an estimate
that depends on the machine).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tools.serving import ROOT, Served, served

README = ROOT / "README.md"
MARK = re.compile(r"^<!-- example: (?P<name>[\w.-]+)(?P<opts>(?: [\w.=-]+)*) -->$")
NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


@dataclass
class Example:
    """A marked block (``code`` lines ``code_at``..) and where its output goes: the lines
    ``out_at``.. (``out_len`` of them), or commands with outputs for a console block."""

    name: str
    options: dict[str, str]
    lang: str
    code: list[str]
    code_at: int
    out_at: int
    out_len: int
    comments: bool = False  # the output is the python block's trailing comments
    items: list[tuple[list[str], list[str], int]] = field(default_factory=list)


def _fence_end(lines: list[str], start: int) -> int:
    for i in range(start + 1, len(lines)):
        if lines[i].strip() == "```":
            return i
    raise ValueError(f"README line {start + 1}: a fenced block that never ends")


def _open(cmd: list[str]) -> bool:
    """Whether a command's lines so far leave a quotation open (it goes on)."""
    try:
        shlex.split("\n".join(cmd)[2:], comments=True)
    except ValueError:
        return True
    return False


def _console_items(body: list[str]) -> list[tuple[list[str], list[str], int]]:
    """A console block's commands: (command lines, output lines, blank lines after)."""
    items: list[tuple[list[str], list[str], int]] = []
    i = 0
    while i < len(body):
        if not body[i].startswith("$ "):
            raise ValueError(f"console example: {body[i]!r} is not under a `$` command")
        cmd = [body[i]]
        while i + 1 < len(body) and (cmd[-1].rstrip().endswith("\\") or _open(cmd)):
            i += 1
            cmd.append(body[i])
        out: list[str] = []
        i += 1
        while i < len(body) and not body[i].startswith("$ "):
            out.append(body[i])
            i += 1
        blanks = len(out) - len("\n".join(out).rstrip("\n").split("\n")) if out else 0
        items.append((cmd, out[: len(out) - blanks], blanks))
    return items


def find(lines: list[str]) -> list[Example]:
    """Every marked example of the README's ``lines``."""
    found = []
    for at, line in enumerate(lines):
        m = MARK.match(line.strip())
        if m is None:
            continue
        name = m["name"]
        opts = {o.partition("=")[0]: o.partition("=")[2] for o in m["opts"].split()}
        start = at + 1
        if start >= len(lines) or not lines[start].startswith("```"):
            raise ValueError(f"README line {at + 1}: example {name} is not followed by a block")
        lang, end = lines[start][3:].strip(), _fence_end(lines, start)
        body = lines[start + 1 : end]
        if lang == "console":
            found.append(
                Example(
                    name,
                    opts,
                    lang,
                    body,
                    start + 1,
                    start + 1,
                    len(body),
                    items=_console_items(body),
                )
            )
            continue
        if lang != "python":
            raise ValueError(f"example {name}: a {lang!r} block; python or console")
        nxt = end + 1
        while nxt < len(lines) and not lines[nxt].strip():
            nxt += 1
        if nxt < len(lines) and lines[nxt].strip() == "```console":
            out_end = _fence_end(lines, nxt)
            found.append(Example(name, opts, lang, body, start + 1, nxt + 1, out_end - nxt - 1))
            continue
        n = len(body)
        while n and body[n - 1].startswith("#"):
            n -= 1
        if n == len(body):
            raise ValueError(f"example {name}: no console block or # comments for its output")
        at_out = start + 1 + n
        found.append(Example(name, opts, lang, body[:n], start + 1, at_out, len(body) - n, True))
    return found


def shown(name: str, readme: Path = README) -> list[str]:
    """The output lines the README shows for the example ``name`` (its ``#`` comments
    without the ``# ``): what tests that pin the README's seeded answers read."""
    lines = readme.read_text().split("\n")
    for ex in find(lines):
        if ex.name == name:
            out = lines[ex.out_at : ex.out_at + ex.out_len]
            return [line.removeprefix("# ") for line in out] if ex.comments else out
    raise KeyError(f"no example {name!r} in {readme}")


def _local(text: str, srv: Served) -> str:
    return text.replace("localhost:8000", f"127.0.0.1:{srv.http}").replace(
        "localhost:50051", f"127.0.0.1:{srv.grpc}"
    )


def _abridge(value: Any, keep: int | None, digits: int | None) -> Any:
    if isinstance(value, list):
        items = [_abridge(v, keep, digits) for v in value]
        return [*items[:keep], "..."] if keep is not None and len(items) > keep else items
    if isinstance(value, dict):
        return {k: _abridge(v, keep, digits) for k, v in value.items()}
    if isinstance(value, float) and digits is not None:
        return round(value, digits)
    return value


def shape_json(text: str, options: dict[str, str]) -> str:
    """A command's JSON output as the example's options show it (else as it came)."""
    if not {"keep", "indent", "round"} & set(options):
        return text
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return text
    keep = int(options["keep"]) if "keep" in options else None
    digits = int(options["round"]) if "round" in options else None
    value = _abridge(value, keep, digits)
    if "indent" in options:
        return json.dumps(value, indent=int(options["indent"]), ensure_ascii=False)
    return json.dumps(value, separators=(",", ":"), ensure_ascii=False)


def run_example(ex: Example, srv: Served, scratch: Path) -> list[str]:
    """The lines the example prints now, laid out as its output lines in the README."""
    if ex.lang == "python":
        proc = subprocess.run(
            [sys.executable, "-c", _local("\n".join(ex.code), srv)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        if proc.returncode != 0:
            raise RuntimeError(f"example {ex.name} failed:\n{proc.stderr[-3000:]}")
        out = proc.stdout.rstrip("\n").split("\n")
        return [f"# {line}" for line in out] if ex.comments else out
    lines: list[str] = []
    for cmd, shown, blanks in ex.items:
        first = cmd[0][2:]
        if len(cmd) == 1 and first.startswith("cat ") and len(first.split()) == 2:
            (scratch / first.split()[1]).write_text("\n".join(shown) + "\n")
            printed = shown
        else:
            script = _local("\n".join([first, *cmd[1:]]), srv)
            proc = subprocess.run(
                ["bash", "-c", script], cwd=scratch, capture_output=True, text=True, timeout=300
            )
            if proc.returncode != 0:
                raise RuntimeError(f"example {ex.name}: `{first}` failed: {proc.stderr[-2000:]}")
            printed = shape_json(proc.stdout.rstrip("\n"), ex.options).split("\n")
        lines += [*cmd, *printed, *[""] * blanks]
    return lines


def _tolerance(token: str) -> float:
    mantissa, _, exp = token.lower().partition("e")
    if "." not in mantissa:
        return 0.0
    last = 10.0 ** -len(mantissa.split(".")[1]) * 10.0 ** int(exp or 0)
    return max(1e-4, last) * 1.0001


def same(old: list[str], new: list[str], volatile: bool = False) -> bool:
    """Whether two outputs agree: the same text between numbers, and numbers within
    1e-4 or the last digit shown (integers exactly); ``volatile``: the text alone."""
    a, b = "\n".join(old), "\n".join(new)
    if NUMBER.split(a) != NUMBER.split(b):
        return False
    if volatile:
        return True
    xs, ys = NUMBER.findall(a), NUMBER.findall(b)
    return all(
        abs(float(x) - float(y)) <= max(_tolerance(x), _tolerance(y))
        for x, y in zip(xs, ys, strict=True)
    )


def update(
    lines: list[str], registry: Path, report: Callable[[str], None] = print
) -> tuple[list[str], list[str]]:
    """The README's lines with every example's output as it is now, and the names of the
    examples whose output differs from what the README shows."""
    examples = find(lines)
    changed, new = [], list(lines)
    with served(registry) as srv, tempfile.TemporaryDirectory(prefix="cddm-readme-") as tmp:
        outs = {ex.name: run_example(ex, srv, Path(tmp)) for ex in examples}
    # replace from the end so the earlier line numbers hold
    for ex in sorted(examples, key=lambda e: e.out_at, reverse=True):
        old = lines[ex.out_at : ex.out_at + ex.out_len]
        if not same(old, outs[ex.name], "volatile" in ex.options):
            changed.append(ex.name)
            report(f"{ex.name}: output differs")
            new[ex.out_at : ex.out_at + ex.out_len] = outs[ex.name]  # else as it was shown
    return new, sorted(changed)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    ap.add_argument("--registry", type=Path, default=ROOT / "registry")
    ap.add_argument("--readme", type=Path, default=README)
    ap.add_argument("--check", action="store_true", help="compare only; exit 1 on a difference")
    args = ap.parse_args(argv)
    text = args.readme.read_text()
    lines = text.split("\n")
    new, changed = update(lines, args.registry)
    n = len(find(lines))
    if args.check:
        print(
            f"{n} examples, {len(changed)} differ" + (f": {', '.join(changed)}" if changed else "")
        )
        return 1 if changed else 0
    if args.readme.read_text() != text:  # edited while the examples ran (minutes)
        print(f"{args.readme} changed while the examples ran: not rewritten; run again")
        return 1
    args.readme.write_text("\n".join(new))
    print(f"{n} examples run; rewritten: {', '.join(changed) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
