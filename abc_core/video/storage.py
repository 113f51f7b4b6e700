"""Where cache files live: a local folder or an S3 prefix. Reading goes through seekable file-likes that count
the bytes they take (an S3 object is read by boto3 ranged GETs behind a small read-ahead cache); writing to S3
uploads a finished local folder, its metadata last, so a reader never sees half an episode."""

from __future__ import annotations

import io
import os
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit


class SourceError(OSError):
    """A cache file cannot be read: missing object, bucket or credentials, or a server that stays away."""


@dataclass(frozen=True)
class S3Location:
    bucket: str
    key: str

    def __str__(self) -> str:
        return f"s3://{self.bucket}/{self.key}"


def parse_s3_uri(uri: str) -> S3Location:
    parts = urlsplit(uri)
    if parts.scheme != "s3" or not parts.netloc:
        raise ValueError(f"{uri}: expected s3://bucket/key")
    return S3Location(parts.netloc, parts.path.lstrip("/"))


def is_s3(uri: str | Path) -> bool:
    return str(uri).startswith("s3://")


def join_uri(base: str | Path, *names: str) -> str:
    """`base/name/...` for a local folder or an s3:// prefix."""
    if is_s3(base):
        return "/".join([str(base).rstrip("/"), *names])
    return str(Path(base).joinpath(*names))


def s3_client(endpoint_url: str | None = None, *, connect_timeout: float = 3.0, read_timeout: float = 10.0):
    """A boto3 S3 client configured by the standard AWS environment variables (AWS_ACCESS_KEY_ID,
    AWS_SECRET_ACCESS_KEY, AWS_DEFAULT_REGION, ...) plus AWS_ENDPOINT_URL for a server other than AWS.
    Retries are ours (see `S3Source`), so botocore makes one attempt per call."""
    import boto3
    from botocore.config import Config

    # A new session reads the environment now (boto3's default session keeps what it first found).
    return boto3.session.Session().client(
        "s3", endpoint_url=endpoint_url or os.environ.get("AWS_ENDPOINT_URL") or None,
        region_name=os.environ.get("AWS_DEFAULT_REGION") or os.environ.get("AWS_REGION") or "us-east-1",
        config=Config(connect_timeout=connect_timeout, read_timeout=read_timeout, retries={"max_attempts": 1},
                      s3={"addressing_style": "path"}))


_TRANSIENT_CODES = {"500", "502", "503", "504", "SlowDown", "InternalError", "RequestTimeout", "ServiceUnavailable"}


def _s3_error(e: Exception, location: S3Location) -> SourceError | None:
    """A clear, permanent error for `e`, or None when it is worth retrying."""
    from boto3.exceptions import S3UploadFailedError
    from botocore.exceptions import ClientError, NoCredentialsError, PartialCredentialsError

    while isinstance(e, S3UploadFailedError) and (e.__cause__ or e.__context__):  # boto3 wraps the S3 error
        e = e.__cause__ or e.__context__

    if isinstance(e, NoCredentialsError | PartialCredentialsError):
        return SourceError(f"{location}: no S3 credentials (set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY)")
    if isinstance(e, ClientError):
        code = str(e.response.get("Error", {}).get("Code", ""))
        status = str(e.response.get("ResponseMetadata", {}).get("HTTPStatusCode", ""))
        if code in _TRANSIENT_CODES or status in _TRANSIENT_CODES:
            return None
        if code in ("NoSuchBucket",):
            return SourceError(f"{location}: no such bucket {location.bucket!r}")
        if code in ("404", "NoSuchKey", "NotFound"):
            return SourceError(f"{location}: no such object")
        if code in ("403", "AccessDenied", "InvalidAccessKeyId", "SignatureDoesNotMatch"):
            return SourceError(f"{location}: access denied ({code}); check the S3 credentials")
        return SourceError(f"{location}: {code or status}: {e}")
    return None  # connection refused, reset, timeouts: transient


def _pause(seconds: float) -> None:
    """The wait before a retry (a function of its own, so that a test can count retries)."""
    time.sleep(seconds)


def with_retries(fn, location: S3Location, retries: int = 4, backoff_s: float = 0.1):
    """Call `fn`, retrying transient S3 failures with exponential backoff; permanent ones raise at once."""
    delay = backoff_s
    for attempt in range(retries + 1):
        try:
            return fn()
        except Exception as e:  # botocore raises many unrelated types for network trouble
            permanent = _s3_error(e, location)
            if permanent is not None:
                raise permanent from e
            if attempt == retries:
                raise SourceError(f"{location}: S3 request failed {retries + 1} times ({type(e).__name__}: {e})") from e
            _pause(delay)
            delay *= 2


class CountingSource(io.RawIOBase):
    """Seekable raw reader; subclasses fill `_read_at`. `bytes_read` counts bytes taken from the backing store."""

    def __init__(self, size: int, name: str):
        super().__init__()
        self.size = size
        self.name = name
        self.bytes_read = 0
        self.requests = 0
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self.size}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def readinto(self, buffer) -> int:
        want = min(len(buffer), self.size - self._pos)
        done = 0
        while done < want:
            data = self._read_at(self._pos, want - done)
            if not data:
                break
            buffer[done: done + len(data)] = data
            done += len(data)
            self._pos += len(data)
        return done

    def prefetch(self, start: int, end: int) -> None:
        """Hint that bytes [start, end) will be read next (one request where the store has a cost per request)."""

    def _read_at(self, pos: int, n: int) -> bytes:
        raise NotImplementedError


class LocalSource(CountingSource):
    def __init__(self, path: str | Path):
        self._file = open(path, "rb")  # noqa: SIM115 - closed in close()
        super().__init__(os.fstat(self._file.fileno()).st_size, str(path))

    def _read_at(self, pos: int, n: int) -> bytes:
        self._file.seek(pos)
        data = self._file.read(n)
        self.bytes_read += len(data)
        self.requests += 1
        return data

    def close(self) -> None:
        self._file.close()
        super().close()


class S3Source(CountingSource):
    """An S3 object read by ranged GETs. Misses fetch `block_size` bytes ahead; `prefetch` fetches an exact range
    in one request. Transient failures are retried with exponential backoff, `retries` times, then raised."""

    def __init__(self, uri: str, client=None, *, block_size: int = 8 * 1024, cache_bytes: int = 8 * 1024 * 1024,
                 retries: int = 4, backoff_s: float = 0.1):
        self.location = parse_s3_uri(uri)
        self.client = client or s3_client()
        self.block_size = block_size
        self.cache_bytes = cache_bytes
        self.retries = retries
        self.backoff_s = backoff_s
        self._segments: OrderedDict[int, bytes] = OrderedDict()  # start offset -> bytes, in LRU order
        self._cached_bytes = 0
        head = self._call(lambda: self.client.head_object(Bucket=self.location.bucket, Key=self.location.key))
        super().__init__(int(head["ContentLength"]), str(self.location))

    def _call(self, fn):
        return with_retries(fn, self.location, self.retries, self.backoff_s)

    def _fetch(self, start: int, end: int) -> bytes:
        end = min(end, self.size)
        rng = f"bytes={start}-{end - 1}"
        data = self._call(lambda: self.client.get_object(
            Bucket=self.location.bucket, Key=self.location.key, Range=rng)["Body"].read())
        self.bytes_read += len(data)
        self.requests += 1
        old = self._segments.pop(start, b"")
        self._segments[start] = data
        self._cached_bytes += len(data) - len(old)
        while self._cached_bytes > self.cache_bytes and len(self._segments) > 1:
            self._cached_bytes -= len(self._segments.popitem(last=False)[1])
        return data

    def _cached(self, pos: int, n: int) -> bytes | None:
        for start, data in reversed(self._segments.items()):
            if start <= pos < start + len(data):
                self._segments.move_to_end(start)
                return data[pos - start: pos - start + n]
        return None

    def prefetch(self, start: int, end: int) -> None:
        missing = start
        while missing < end:
            hit = self._cached(missing, end - missing)
            if not hit:
                break
            missing += len(hit)
        if missing < end:
            self._fetch(missing, end)

    def _read_at(self, pos: int, n: int) -> bytes:
        hit = self._cached(pos, n)
        if hit is not None:
            return hit
        return self._fetch(pos, pos + max(n, self.block_size))[:n]


def _local_file(uri: str | Path) -> Path:
    path = Path(str(uri).removeprefix("file://"))
    if not path.is_file():
        raise SourceError(f"{path}: no such file")
    return path


def open_source(uri: str | Path, *, client=None) -> CountingSource:
    if is_s3(uri):
        return S3Source(str(uri), client)
    return LocalSource(_local_file(uri))


def read_bytes(uri: str | Path, *, client=None) -> bytes:
    """A whole small file (metadata, states_actions.bin) in one request."""
    if is_s3(uri):
        location = parse_s3_uri(str(uri))
        client = client or s3_client()
        return with_retries(lambda: client.get_object(Bucket=location.bucket, Key=location.key)["Body"].read(),
                            location)
    return _local_file(uri).read_bytes()


def upload_folder(local: Path, prefix_uri: str, *, last: str | None = None, client=None) -> None:
    """Upload the files of `local` to `prefix_uri/<name>` (multipart for large files), `last` after the rest."""
    from boto3.s3.transfer import TransferConfig

    client = client or s3_client()
    files = sorted(p for p in Path(local).iterdir() if p.is_file())
    files.sort(key=lambda p: p.name == last)
    for f in files:
        location = parse_s3_uri(join_uri(prefix_uri, f.name))
        with_retries(lambda f=f, location=location: client.upload_file(
            str(f), location.bucket, location.key, Config=TransferConfig(multipart_threshold=8 * 1024 * 1024)),
            location)


def write_bytes(uri: str | Path, data: bytes, *, client=None) -> None:
    """Write a small file atomically: temp file + rename locally, a single PUT on S3."""
    if is_s3(uri):
        location = parse_s3_uri(str(uri))
        client = client or s3_client()
        with_retries(lambda: client.put_object(Bucket=location.bucket, Key=location.key, Body=data), location)
        return
    path = Path(str(uri).removeprefix("file://"))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)
