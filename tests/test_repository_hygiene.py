"""No tracked file numbers the rounds of development work or names a path of one machine.

Every file `git ls-files` lists (from the repository root) is read as UTF-8, errors ignored; a file with a NUL
byte in it is binary and skipped (the .npz and .h5 data); notebooks are read as their JSON text, stored outputs
included. Each line is matched against the patterns below (S stands for the word "session" or "sessions"):

(a) rounds of development work, case-insensitive:
    - `ordinal S`: an ordinal word, first to twentieth, or a digit ordinal (1st, 2nd, 3rd, 9th, 21st) right
      before S;
    - `S number`: S right before a number (S 7, S #7);
    - `deictic S`: this, last, previous, next, earlier or prior right before S;
    - `round of work`: "round N of work" or "<ordinal> round of work" (the development may be named: "of the
      development work").
    The word S has legitimate uses in the tree, and these patterns leave them alone: the module
    `calibration.session` and `CalibrationJob` (a calibration is one run of `jdem calibrate`, and the word
    comes there after a dot or as part of a name), pytest's test session (tests/conftest.py: "per test S",
    "gives each S its own cache folder"), and a TensorFlow S option (benchmarks/components.py). A benchmark's
    rounds ("three interleaved rounds", `--rounds 3`, "round 1: p-steps/s") are not "of work".
(b) a path of one machine:
    - `machine path`: a path that starts at the root folder tmp, work, root or Users (as a whole word: the bare
      folder counts too), or at home/NAME; not when a letter, digit, dot, slash, plus, hyphen or tilde comes
      right before the slash, so that no part of a URL, a relative path or base64 image data in a notebook
      matches. Code that needs a temporary folder makes one (pytest's tmp_path, tempfile) and names no literal.
    - `drive path`: a capital drive letter, a colon and one or more backslashes, not followed by n, r, t, 0, a
      quote, a backslash or a space (so that a string ending "failed:" plus a newline escape is not a
      Windows path).

The test's own source does not match its patterns: the words and paths the patterns look for are built from
pieces (`_S`, `_SLASH`), here and in the matcher's own check, so this file is scanned like every other one.
`ALLOWED` would take the exact (path, line) of a legitimate hit, with the reason why it cannot be rewritten;
it is empty.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

_S = "ses" + "sion"  # the word, in pieces so that this source does not match
_SLASH = "/"
_ORDINAL_WORDS = (
    "first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|thirteenth|fourteenth|"
    "fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth"
)
_ORDINAL = rf"(?:{_ORDINAL_WORDS}|\d+(?:st|nd|rd|th))"

PATTERNS: dict[str, re.Pattern[str]] = {
    "ordinal S": re.compile(rf"\b{_ORDINAL}[\s-]+{_S}s?\b", re.IGNORECASE),
    "S number": re.compile(rf"\b{_S}s?\s+#?\d", re.IGNORECASE),
    "deictic S": re.compile(rf"\b(?:this|last|previous|next|earlier|prior)\s+{_S}s?\b", re.IGNORECASE),
    "round of work": re.compile(
        rf"\b(?:rounds?\s+\d+|{_ORDINAL}\s+round)\s+of\s+(?:the\s+)?(?:development\s+)?work\b", re.IGNORECASE
    ),
    "machine path": re.compile(rf"(?<![\w./+~-]){_SLASH}(?:(?:tmp|work|root|Users)\b|home{_SLASH}[A-Za-z_])"),
    "drive path": re.compile(r"\b[A-Z]" + r":\\+(?![nrt0\"'\\\s])"),
}

ALLOWED: set[tuple[str, str]] = set()  # (path, the line's text stripped): none


def hits(text: str) -> list[tuple[int, str, str]]:
    """(line number, pattern name, matched text) of every match in the text."""
    found = []
    for number, line in enumerate(text.splitlines(), start=1):
        for name, pattern in PATTERNS.items():
            found.extend((number, name, match.group(0)) for match in pattern.finditer(line))
    return found


def tracked_files() -> list[str]:
    try:
        listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [name for name in listed.decode().split("\0") if name]


def test_the_matcher_flags_rounds_of_work_and_machine_paths() -> None:
    flagged = [
        f"timed in the ninth {_S}, 2026-12-20",
        f"as in the 3rd {_S}'s table",
        f"({_S} 7)",
        f"slower than the last {_S}'s",
        f"in the sixteenth and seventeenth {_S}s'",
        "the second round " + "of work",
        f"data in {_SLASH}tmp{_SLASH}rec9",
        f"cd {_SLASH}work{_SLASH}main",
        f"`{_SLASH}home{_SLASH}ann/jdem`",
        f"open('{_SLASH}Users{_SLASH}ann/run.h5')",
        "C" + r":\Users\ann",
        "D" + r":\\\\data",  # a Windows path in a notebook's JSON
    ]
    legitimate = [
        f"from calibration.{_S} import CalibrationJob, calibrate",
        f"one fresh folder per test {_S}, shared by the xdist workers",
        f"tests/conftest.py gives each {_S} its own cache folder",
        f"a {_S} option, not an XLA flag",
        "three interleaved rounds of the four beds (`--rounds 3`)",
        "| N | round 1: p-steps/s | round 2 |",
        "def test_run(tmp_path): out = tmp_path / 'run.h5'",
        f"https://example.org{_SLASH}tmp{_SLASH}x, experiments{_SLASH}work{_SLASH}a.toml, ~{_SLASH}work",
        'raise RuntimeError(f"worker failed:\\n{stderr}")',
        '"if TYPE_CHECKING:\\n    from jdem.forward import WindowResult\\n"',
        "iVBORw0KGgoAAAANSUhEUgAA+" + _SLASH + "tmp" + _SLASH + "Q",  # base64 data
    ]
    assert all(hits(text) for text in flagged), [text for text in flagged if not hits(text)]
    assert not any(hits(text) for text in legitimate), [hits(text) for text in legitimate]


def test_no_tracked_file_numbers_rounds_of_work_or_names_a_machine_path() -> None:
    problems = []
    for name in tracked_files():
        path = ROOT / name
        if not path.is_file():  # deleted in the work tree, or a submodule
            continue
        data = path.read_bytes()
        if b"\0" in data:
            continue
        lines = data.decode("utf-8", errors="ignore").splitlines()
        for number, pattern, matched in hits("\n".join(lines)):
            if (name, lines[number - 1].strip()) in ALLOWED:
                continue
            problems.append(f"{name}:{number}: {matched!r} ({pattern})")
    assert not problems, f"{len(problems)} hits:\n" + "\n".join(problems)
