"""Task descriptions that say the same thing: ABC-130K's task names are often grammatical variants of one task
("sorting legos into containers", "sort the legos into the containers"), and its statistics count them as one.
`task_key` is what such variants share: case, punctuation, articles and inflections removed."""

from __future__ import annotations

import re
import unicodedata
from functools import cache

import snowballstemmer

#: words that change no task: articles (the paper's variants differ by them) and politeness
IGNORED = frozenset({"a", "an", "the", "please"})
_WORD = re.compile(r"[^\W_]+")


@cache
def _stemmer():
    return snowballstemmer.stemmer("english")


def task_key(text: str) -> str:
    """The normal form of a task description: NFKC, lower case, words only (punctuation and underscores are
    separators), articles dropped, each word reduced to its stem (sorting/sorts/sort -> sort, legos -> lego).
    Two descriptions with one key are proposed as one task."""
    words = [w for w in _WORD.findall(unicodedata.normalize("NFKC", text).casefold()) if w not in IGNORED]
    return " ".join(_stemmer().stemWords(words))
