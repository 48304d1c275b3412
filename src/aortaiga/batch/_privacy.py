"""Keep the input's paths out of what a cohort writes and prints.

A cohort's folder and file names often carry a patient's name ("SMITH^JOHN/", "Smith John.nii.gz"),
and aortaiga's error messages name the file they are about. :class:`Scrubber` replaces, in a
message, every occurrence of the cohort's root folders by ``<input>`` and every name of a file
or folder under them that stands as a path component or a file name (after ``/``, at the start,
after ``": "``, ``", "``, a quote or a bracket, and up to the next such mark) by ``<name>``. A
name that only appears as a word of a sentence ("the series is ...") is left: such a name is not
a file of the message.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable
from pathlib import Path

__all__ = ["Scrubber", "names_under"]

#: the most names taken from one folder tree (a study's folder holds a few hundred files)
_MAX_NAMES = 100_000
_BEFORE = r"(?:^|(?<=[/\\'\"(\[])|(?<=, )|(?<=: )|(?<=; ))"
_AFTER = r"(?=$|[/\\'\"),:;\]]| \()"


def names_under(path: Path, limit: int = _MAX_NAMES) -> set[str]:
    """The names of ``path`` and of every file and folder below it (a file: itself)."""
    names = {path.name}
    if path.is_dir():
        for _, dirs, files in os.walk(path):
            names.update(dirs)
            names.update(files)
            if len(names) > limit:
                break
    return names


class Scrubber:
    """``scrubber(text)``: ``text`` without the given roots and names (module docstring).

    Args:
        roots: folders (absolute); their resolved forms are scrubbed too.
        names: file and folder names to scrub where they stand as a path component.
    """

    def __init__(self, roots: Iterable[str | os.PathLike], names: Iterable[str] = ()):
        forms = set()
        for root in roots:
            root = Path(root)
            if root.is_absolute():
                forms.update({str(root), str(root.resolve())})
        self._roots = sorted((f for f in forms if f not in ("/", "")), key=len, reverse=True)
        words = sorted({n for n in names if n and n not in (".", "..")}, key=len, reverse=True)
        self._names = (re.compile(_BEFORE + "(?:" + "|".join(map(re.escape, words)) + ")" + _AFTER)
                       if words else None)

    def __call__(self, text: str) -> str:
        for root in self._roots:
            text = text.replace(root, "<input>")
        if self._names is not None:
            text = self._names.sub("<name>", text)
        return text
