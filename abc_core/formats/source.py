"""Source URIs: where an episode came from. `file:///abs/path`, with `#key=value` for one episode of a
multi-episode container (a LeRobot dataset)."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import parse_qsl, quote, unquote, urlencode, urlsplit


def source_uri(path: Path, **fragment: object) -> str:
    uri = "file://" + quote(str(Path(path).resolve()))
    if fragment:
        uri += "#" + urlencode({k: str(v) for k, v in fragment.items()})
    return uri


def source_path(uri: str) -> tuple[Path, dict[str, str]]:
    parts = urlsplit(uri)
    if parts.scheme != "file":
        raise ValueError(f"{uri}: expected a file:// source URI")
    return Path(unquote(parts.path)), dict(parse_qsl(parts.fragment))


def unreadable(path: Path, what: str) -> str | None:
    """Why `path` cannot be read as `what`, or None: missing, or not a regular file (a FIFO or a device would
    block a reader or never end; a folder is not a file)."""
    if not path.exists():
        return f"missing {what}"
    if not path.is_file():
        return f"{what} is not a regular file"
    return None
