"""Pieces shared by the benchmark reports: Markdown tables, the machine, and the sections
of ``docs/performance.md`` that each bench command rewrites (``--report FILE``)."""

from __future__ import annotations

import contextlib
import datetime
import io
import os
import platform
import re
import stat
import sys
from pathlib import Path

from cbfrrt.experiments.errors import EXIT_OK, InputError, mark_complete
from cbfrrt.experiments.outputs import (
    atomic_output_dir,
    check_destination,
    check_name_lengths,
    check_writable_folder,
    versions,
    write_text_atomic,
)

SECTION_BEGIN = "<!-- begin: written by {key}; regenerate with it, do not edit -->"
SECTION_END = "<!-- end: {key} -->"


def fmt(x, spec: str) -> str:
    """``x`` formatted with ``spec``; ``-`` for a missing value."""
    return "-" if x is None else format(x, spec)


def md_table(head: list[str], rows: list[list]) -> str:
    """A Markdown table with padded columns."""
    widths = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]

    def line(cells):
        return "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(head), sep] + [line(r) for r in rows])


def machine_info() -> dict:
    """CPU model, core counts and platform of this machine."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    return {"cpu_model": model, "cpu_count": os.cpu_count(), "cpu_usable": usable,
            "platform": platform.platform()}


def demote(md: str, levels: int = 2) -> str:
    """Markdown with every heading ``levels`` deeper (a report inside another file)."""
    return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + levels) + " ", md, flags=re.M)


def replace_section(text: str, key: str, body: str) -> str:
    """``text`` with the section of ``key`` (between its markers) replaced by ``body``;
    a section not there yet is appended."""
    begin, end = SECTION_BEGIN.format(key=key), SECTION_END.format(key=key)
    block = f"{begin}\n{body.strip()}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if pattern.search(text):
        return pattern.sub(lambda _: block, text, count=1)
    return text.rstrip("\n") + ("\n\n" if text.strip() else "") + block + "\n"


def check_report(path: str | os.PathLike | None, owner_tag: str | None = None) -> Path | None:
    """``--report FILE`` as a path, checked before any work (exit 2): a Markdown file with
    a UTF-8 name, in an existing folder cbfrrt may write in (with room),
    and either new or a writable UTF-8 text file (``owner_tag``: whose first line is that
    tag, a report cbfrrt wrote). The campaign calls this too."""
    if path is None:
        return None
    text = os.fspath(path)
    if not text.strip() or "\0" in text:
        raise InputError(f"--report {text!r}: expected a Markdown file (.md)")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise InputError(f"--report {ascii(text)}: the name is not valid UTF-8; give the "
                         "report a UTF-8 name") from None
    path = Path(text)
    if path.suffix != ".md":
        raise InputError(f"--report {path}: expected a Markdown file (.md)")
    check_name_lengths(Path(os.path.abspath(path)), f"--report {path}")
    if not path.parent.is_dir():
        raise InputError(f"--report {path}: no folder {path.parent}")
    check_writable_folder(path.parent, f"--report {path}")
    if os.path.lexists(path):
        _check_existing_report(path, owner_tag)
    return path


def _check_existing_report(path: Path, owner_tag: str | None) -> None:
    """An existing report is replaced (atomically) only if it is a regular, writable,
    readable UTF-8 file (and starts with ``owner_tag``, if given)."""
    st = os.lstat(path)
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"--report {path}: exists and is not a file")
    if not st.st_mode & stat.S_IWUSR:
        raise InputError(f"--report {path}: is read-only; cbfrrt does not replace it "
                         "(make it writable or give another --report)")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"--report {path}: cannot be read as UTF-8 text "
                         f"({' '.join(str(err).split())})") from None
    if owner_tag is not None and text.splitlines()[:1] != [owner_tag]:
        raise InputError(f"--report {path}: exists and is not a report cbfrrt wrote (its "
                         "first line is not cbfrrt's tag); cbfrrt does not replace it")


def update_report(path: str | os.PathLike | None, key: str, body: str) -> None:
    """Rewrite the section ``key`` of the Markdown file ``path`` (atomically); the rest of
    the file is kept."""
    path = check_report(path)
    if path is None:
        return
    try:
        text = path.read_text(encoding="utf-8") if path.exists() else ""
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"--report {path}: cannot be read ({err})") from None
    write_text_atomic(path, replace_section(text, key, body))


class _Tee(io.TextIOBase):
    """Writes to the real stdout and keeps a copy."""

    def __init__(self, out):
        self.out, self.copy = out, io.StringIO()

    def write(self, text: str) -> int:
        self.copy.write(text)
        return self.out.write(text)

    def flush(self) -> None:
        self.out.flush()


@contextlib.contextmanager
def tee_stdout():
    """What is printed inside, printed as usual and kept (``.copy.getvalue()``)."""
    tee = _Tee(sys.stdout)
    with contextlib.redirect_stdout(tee):
        yield tee


def check_outputs(args) -> None:
    """``--out`` and ``--report`` checked before any work (exit 2 if either is unsafe)."""
    out = getattr(args, "out", None)
    if out is not None:
        out = check_destination(out, "bench")
    report = check_report(getattr(args, "report", None))
    if out is not None and report is not None and _inside(report, out):
        raise InputError(f"--report {report}: is inside --out {out}, which is replaced "
                         "whole; give a report outside it")


def _inside(path: Path, folder: Path) -> bool:
    """``path`` lies in ``folder`` (after resolving links of the existing parts)."""
    p = Path(os.path.abspath(path)).parent.resolve() / path.name
    f = Path(os.path.abspath(folder)).parent.resolve() / folder.name
    return f in p.parents


def text_report(command: str, text: str) -> str:
    """Markdown of a benchmark that prints text: the command, date, machine, the text."""
    m = machine_info()
    date = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return (f"### `{command}`\n\n{date}; {m['cpu_model']}, {m['cpu_count']} cores "
            f"({m['cpu_usable']} usable)\n\n```text\n{text.strip()}\n```\n")


def publish_text(args, text: str, data=None) -> None:
    """A printed benchmark's outputs: ``--out`` (``results.json`` with ``data``,
    ``results.md``) and the command's section of ``--report``."""
    md = text_report(args.command_line, text)
    if args.out:
        with atomic_output_dir(args.out, "bench") as od:
            od.write_json("results.json", {"command": args.command_line, "machine": machine_info(),
                                           "versions": versions(), "results": data,
                                           "printed": text})
            od.path("results.md").write_text(md, encoding="utf-8")
        print(f"wrote {args.out}/ (results.json, results.md)", file=sys.stderr)
    update_report(args.report, args.command_line, md)
    mark_complete(EXIT_OK)  # a signal from here on keeps the published output
