"""Run the README's first command (its ``bwim`` part) and every command of its tour.

What a newcomer does after cloning: the README's first command (``pip install . && bwim
weigh ...``: the ``bwim`` parts are run, the installation is the
environment's own), then, in order, every command of the ``bash`` blocks of the README's section
"A tour", as written (``--plot`` where the README shows it, shell variables such as ``M=...``
included).  They run in one bash shell (``set -euo pipefail``) in a temporary folder holding a copy
of the repository's ``problems/`` (the README's commands name ``problems/...`` relative to the
clone); the first command that exits non-zero stops the tour, and this script exits with its code.

``bwim`` is the current environment's: the ``bwim`` executable beside this Python, else (or with
``--module``) ``python -m bwim`` with this Python, so from a checkout
``PYTHONPATH=$PWD python scripts/readme_tour.py --module`` runs the checkout's code.
``.ci/run`` runs it in a fresh virtual environment that has only ``pip install .``.

Run:  python scripts/readme_tour.py [--module] [--list] [--dir DIR] [--timeout SECONDS]
"""
from __future__ import annotations

import argparse
from pathlib import Path
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
TOUR_HEADING = "## A tour"

_FENCE = re.compile(r"^```(\w*)\s*$")


def code_blocks(text: str, language: str = "bash") -> list[list[str]]:
    """The fenced code blocks of ``language`` in ``text``, each as its lines."""
    blocks, current = [], None
    for line in text.splitlines():
        m = _FENCE.match(line.strip())
        if current is None:
            if m and m.group(1):
                current = [] if m.group(1) == language else False
            elif m:
                current = False            # an unlabelled block: skipped
        elif m and not m.group(1):
            if current is not False:
                blocks.append(current)
            current = None
        elif current is not False:
            current.append(line)
    return blocks


def commands(lines: list[str]) -> list[str]:
    """The shell commands of a block's lines: continuations (``\\``) joined, blank lines and whole-line
    comments left out."""
    out, pending = [], ""
    for line in lines:
        if line.rstrip().endswith("\\"):
            pending += line.strip()[:-1].strip() + " "
            continue
        line = pending + line.strip()
        pending = ""
        if line and not line.startswith("#"):
            out.append(line)
    if pending.strip():
        out.append(pending.strip())
    return out


def section(text: str, heading: str) -> str:
    """The part of ``text`` from the line ``heading`` to the next heading of the same level."""
    lines = text.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == heading)
    except StopIteration:
        raise ValueError(f"README.md has no section {heading!r}") from None
    level = heading.split(" ", 1)[0] + " "
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith(level)), len(lines))
    return "\n".join(lines[start:end])


def first_command_bwim_parts(text: str) -> list[str]:
    """The ``bwim ...`` parts of the README's first command (the first line of its first bash block,
    split at ``&&``)."""
    blocks = code_blocks(text)
    if not blocks or not commands(blocks[0]):
        raise ValueError("README.md has no bash block with a first command")
    first = commands(blocks[0])[0]
    parts = [p.strip() for p in first.split("&&")]
    bwim = [p for p in parts if p.split(" ", 1)[0] == "bwim"]
    if not bwim:
        raise ValueError(f"README.md's first command runs no bwim command: {first[:80]!r}")
    return bwim


def tour_commands(text: str) -> list[str]:
    """Every command of the bash blocks of the README's tour, in order."""
    blocks = code_blocks(section(text, TOUR_HEADING))
    out = [c for block in blocks for c in commands(block)]
    if not out:
        raise ValueError(f"README.md's section {TOUR_HEADING!r} has no bash command")
    return out


def all_commands(text: str) -> list[str]:
    """What the tour check runs: the first command's bwim parts, then the tour's commands."""
    return first_command_bwim_parts(text) + tour_commands(text)


def bwim_invocation(module: bool) -> list[str]:
    """How ``bwim`` is run: the executable beside this Python, else this Python's ``-m bwim``."""
    exe = Path(sys.executable).parent / "bwim"
    if not module and exe.is_file():
        return [str(exe)]
    return [sys.executable, "-m", "bwim"]


def shell_script(cmds: list[str], bwim: list[str]) -> str:
    """One bash script running ``cmds`` in order, ``bwim`` being ``bwim``; each command echoed,
    timed, and the failing one named."""
    q = " ".join(shlex.quote(a) for a in bwim)
    lines = ["set -euo pipefail",
             f'bwim() {{ command {q} "$@"; }}',
             "__ms() { echo $(( $(date +%s%N) / 1000000 )); }",
             "trap 'echo \"readme_tour: FAILED (exit $?): $BASH_COMMAND\" >&2' ERR"]
    for i, cmd in enumerate(cmds, 1):
        shown = shlex.quote(f"[{i}/{len(cmds)}] $ {cmd}")
        lines += [f"printf '%s\\n' {shown} >&2", "__t0=$(__ms)", cmd,
                  "__dt=$(( $(__ms) - __t0 ))",
                  f"printf 'readme_tour: [{i}/{len(cmds)}] ok in %d.%d s\\n' "
                  "$(( __dt / 1000 )) $(( __dt % 1000 / 100 )) >&2"]
    return "\n".join(lines) + "\n"


def run_tour(cmds: list[str], folder: Path, bwim: list[str], timeout: float) -> int:
    """Run ``cmds`` in ``folder`` (a copy of ``problems/`` is put there); returns bash's exit code."""
    shutil.copytree(ROOT / "problems", folder / "problems", dirs_exist_ok=True)
    script = folder / "readme_tour.sh"
    script.write_text(shell_script(cmds, bwim))
    try:
        return subprocess.run(["bash", str(script)], cwd=folder, timeout=timeout).returncode
    except subprocess.TimeoutExpired:
        print(f"readme_tour: the tour did not finish within {timeout:g} s", file=sys.stderr)
        return 124


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--module", action="store_true",
                    help="run bwim as 'python -m bwim' with this Python (default: the bwim "
                         "executable beside this Python, if there is one)")
    ap.add_argument("--list", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--dir", default=None,
                    help="run in this folder and keep it (default: a temporary folder, removed)")
    ap.add_argument("--timeout", type=float, default=900.0, help="for the whole tour [s] (default 900)")
    args = ap.parse_args(argv)

    cmds = all_commands(README.read_text(encoding="utf-8"))
    if args.list:
        print("\n".join(cmds))
        return 0
    bwim = bwim_invocation(args.module)
    print(f"readme_tour: {len(cmds)} commands from README.md, bwim = {' '.join(bwim)}", file=sys.stderr)
    t0 = time.perf_counter()
    if args.dir:
        folder = Path(args.dir)
        folder.mkdir(parents=True, exist_ok=True)
        rc = run_tour(cmds, folder, bwim, args.timeout)
    else:
        with tempfile.TemporaryDirectory(prefix="bwim-tour-") as tmp:
            rc = run_tour(cmds, Path(tmp), bwim, args.timeout)
    verdict = "passed" if rc == 0 else f"failed (exit {rc})"
    print(f"readme_tour: {verdict} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
