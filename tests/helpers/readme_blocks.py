"""Extract and run the code blocks of the README and the docs pages that are marked for testing.

A block is marked by an HTML comment on the line right above its fence (invisible on GitHub):

    <!-- readme-test -->                                   run as written
    <!-- readme-test: "--frames 300" -> "--frames 10" -->  run with these replacements (small sizes)

Several replacements are separated by ``;``; each must occur in its block (a stale marker is an
error). ``bash`` blocks run with ``bash -euo pipefail``, ``python`` blocks with the test's
interpreter; all marked blocks run in README order in one working folder, so a later block uses
what an earlier one wrote (world -> shards -> fit -> evaluate), as a user pasting them would.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

MARKER = re.compile(r"^<!--\s*readme-test(?::\s*(?P<subs>.*?))?\s*-->\s*$")
FENCE = re.compile(r"^```(?P<lang>\w*)\s*$")
SUBSTITUTION = re.compile(r'^"(?P<old>(?:[^"\\]|\\.)*)"\s*->\s*"(?P<new>(?:[^"\\]|\\.)*)"$')
LANGUAGES = {"bash", "sh", "python"}


@dataclass(frozen=True)
class Block:
    """One fenced code block: its language, its first code line (1-based) and its text."""

    lang: str
    line: int
    code: str
    marked: bool = False
    substitutions: tuple[tuple[str, str], ...] = ()
    page: str = "README"  # the Markdown file it came from, for messages

    def runnable_code(self) -> str:
        """The code with the marker's replacements applied."""
        code = self.code
        for old, new in self.substitutions:
            if old not in code:
                raise ValueError(
                    f"{self.page} line {self.line}: the marker replaces {old!r}, which is not in the block"
                )
            code = code.replace(old, new)
        return code


def _parse_substitutions(text: str, line: int, page: str = "README") -> tuple[tuple[str, str], ...]:
    subs = []
    for part in filter(None, (p.strip() for p in text.split(";"))):
        m = SUBSTITUTION.match(part)
        if not m:
            raise ValueError(f'{page} line {line}: bad readme-test replacement {part!r} (want "old" -> "new")')
        subs.append((m["old"].replace('\\"', '"'), m["new"].replace('\\"', '"')))
    return tuple(subs)


def extract_blocks(text: str, page: str = "README") -> list[Block]:
    """Every fenced block of a Markdown text (the file ``page``), marked or not, in order."""
    lines = text.splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            marker = MARKER.match(lines[i])
            if marker and not (i + 1 < len(lines) and FENCE.match(lines[i + 1]) and FENCE.match(lines[i + 1])["lang"]):
                raise ValueError(f"{page} line {i + 1}: a readme-test marker must sit right above a code fence")
            i += 1
            continue
        start = i + 1
        end = start
        while end < len(lines) and not lines[end].startswith("```"):
            end += 1
        if end == len(lines):
            raise ValueError(f"{page} line {i + 1}: code fence never closed")
        marker = MARKER.match(lines[i - 1]) if i > 0 else None
        lang = m["lang"]
        if marker and lang not in LANGUAGES:
            raise ValueError(f"{page} line {i + 1}: a marked block must be one of {sorted(LANGUAGES)}, not {lang!r}")
        subs = _parse_substitutions(marker["subs"] or "", i, page) if marker else ()
        blocks.append(Block(lang, start + 1, "\n".join(lines[start:end]) + "\n", bool(marker), subs, page))
        i = end + 1
    return blocks


def run_block(block: Block, cwd: Path, env: dict[str, str] | None = None, timeout: float = 600) -> str:
    """Run one block in ``cwd``; returns its output, raises AssertionError naming the block's
    page and line and the tail of its output when it fails."""
    code = block.runnable_code()
    argv = [sys.executable, "-c", code] if block.lang == "python" else ["bash", "-euo", "pipefail", "-c", code]
    proc = subprocess.run(
        argv, cwd=cwd, env={**os.environ, **(env or {})}, capture_output=True, text=True, timeout=timeout
    )
    out = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise AssertionError(
            f"{block.page} block at line {block.line} ({block.lang}) failed with exit code "
            f"{proc.returncode}:\n{code}\n--- output (tail) ---\n{out[-4000:]}"
        )
    return out
