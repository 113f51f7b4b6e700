"""The local SeaweedFS S3 test server: signed boto3 round trips, ranged reads, multipart, restart and shutdown."""

from __future__ import annotations

import os
import time
from pathlib import Path

import boto3
import pytest
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import ClientError, EndpointConnectionError
from s3_server import SeaweedS3

BUCKET = "test-bucket"
PAYLOAD = os.urandom(3 * 1024 * 1024 + 123)  # ~3 MB, not a multiple of any chunk size


@pytest.fixture(scope="module")
def s3():
    with SeaweedS3() as server:
        server.create_bucket(BUCKET)
        yield server


@pytest.fixture(scope="module")
def client(s3):
    return s3.client()


@pytest.fixture(scope="module")
def stored(client):
    client.put_object(Bucket=BUCKET, Key="blob.bin", Body=PAYLOAD)
    return "blob.bin"


def test_starts_quickly(s3):
    assert s3.running
    assert s3.startup_seconds is not None and s3.startup_seconds < 30


def test_put_get_roundtrip(client, stored):
    got = client.get_object(Bucket=BUCKET, Key=stored)
    assert got["ContentLength"] == len(PAYLOAD)
    assert got["Body"].read() == PAYLOAD


def test_ranged_get(client, stored):
    got = client.get_object(Bucket=BUCKET, Key=stored, Range="bytes=100-199")
    assert got["ResponseMetadata"]["HTTPStatusCode"] == 206
    assert got["ContentRange"] == f"bytes 100-199/{len(PAYLOAD)}"
    assert got["Body"].read() == PAYLOAD[100:200]


def test_multipart_upload(client, tmp_path):
    src = tmp_path / "big.bin"
    data = os.urandom(12 * 1024 * 1024 + 7)
    src.write_bytes(data)
    # S3's minimum part size is 5 MiB, so 12 MiB in 5 MiB parts is three parts.
    cfg = TransferConfig(multipart_threshold=5 * 1024 * 1024, multipart_chunksize=5 * 1024 * 1024)
    client.upload_file(str(src), BUCKET, "big.bin", Config=cfg)
    head = client.head_object(Bucket=BUCKET, Key="big.bin")
    # A multipart ETag is "<md5 of part md5s>-<part count>"; a plain PUT has no suffix.
    assert head["ETag"].strip('"').endswith("-3")
    assert head["ContentLength"] == len(data)
    assert client.get_object(Bucket=BUCKET, Key="big.bin")["Body"].read() == data


def test_head_missing_is_404(client):
    with pytest.raises(ClientError) as info:
        client.head_object(Bucket=BUCKET, Key="no/such/key")
    assert info.value.response["ResponseMetadata"]["HTTPStatusCode"] == 404


def test_wrong_secret_is_rejected(s3):
    bad = boto3.client(
        "s3",
        endpoint_url=s3.endpoint_url,
        aws_access_key_id=s3.access_key,
        aws_secret_access_key="not-the-secret",
        region_name=s3.region,
        config=Config(retries={"max_attempts": 1}, s3={"addressing_style": "path"}),
    )
    with pytest.raises(ClientError) as info:
        bad.list_buckets()
    assert info.value.response["Error"]["Code"] == "SignatureDoesNotMatch"


def test_env_points_at_server(s3, monkeypatch):
    for key, value in s3.env().items():
        monkeypatch.setenv(key, value)
    names = [b["Name"] for b in boto3.client("s3").list_buckets()["Buckets"]]
    assert BUCKET in names


def test_restart_keeps_data(s3, client, stored):
    s3.restart()
    assert client.get_object(Bucket=BUCKET, Key=stored)["Body"].read() == PAYLOAD
    s3.kill()  # a crash, not a clean shutdown
    s3.start()
    assert client.get_object(Bucket=BUCKET, Key=stored, Range="bytes=0-9")["Body"].read() == PAYLOAD[:10]


def test_after_stop_requests_fail_fast(s3):
    # Last in the module: it takes the shared server down for good.
    fast = s3.client(connect_timeout=1, read_timeout=2, retries={"max_attempts": 1})
    root = s3.root
    s3.stop()
    assert not s3.running
    assert root is not None and not root.exists()
    left = [p for port in s3.ports.values() for p in Path("/tmp").glob(f"seaweedfs-*-grpc-{port}.sock")]
    assert not left, f"sockets left behind: {left}"
    t0 = time.monotonic()
    with pytest.raises(EndpointConnectionError):
        fast.head_object(Bucket=BUCKET, Key="blob.bin")
    assert time.monotonic() - t0 < 5
