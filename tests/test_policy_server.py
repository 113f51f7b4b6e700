"""`abc_core.robot.policy_server`: a checkpoint served over openpi's websocket protocol, read by the real
`openpi-client` package and by our own client; image layouts, the RTC prefix, error frames, api keys, /healthz."""

from __future__ import annotations

import json
import logging
import urllib.request

import cv2
import numpy as np
import pytest
import torch
from conftest import tiny_checkpoint
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from abc_core import layout
from abc_core.robot import wire
from abc_core.robot.client import PolicyClient, PolicyUnavailable
from abc_core.robot.policy_server import PolicyServer, ServedPolicy, decode_image, parse_observation

PROMPT = "put the bottle in the bin"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """Action statistics that are not the identity, so a prefix that went through normalize and back would show."""
    rng = np.random.default_rng(0)
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt"), rng.normal(size=layout.DIM),
                           rng.uniform(0.1, 2, layout.DIM))


@pytest.fixture(scope="module")
def served(checkpoint):
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield ServedPolicy(checkpoint, prompt=PROMPT)
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def server(served):
    with PolicyServer(served, port=0) as running:
        yield running


def observation(seed: int = 0, **extra) -> dict:
    rng = np.random.default_rng(seed)
    images = {role: rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for role in layout.CAMERA_ROLES}
    return {"images": images, "state": rng.normal(size=layout.DIM).astype(np.float32), "prompt": PROMPT, **extra}


def test_openpi_client_gets_metadata_and_a_chunk_of_absolute_actions(server):
    client = WebsocketClientPolicy(server.url)
    meta = client.get_server_metadata()
    assert meta["action_horizon"] == layout.CHUNK and meta["action_dim"] == layout.DIM and meta["fps"] == 30
    assert meta["default_prompt"] == PROMPT
    answer = client.infer(observation())
    assert answer["actions"].shape == (layout.CHUNK, layout.DIM) and answer["actions"].dtype == np.float32
    assert np.isfinite(answer["actions"]).all()
    assert answer["prefix_length"] == 0 and answer["server_timing"]["infer_ms"] > 0


def test_the_prefix_comes_back_as_sent_and_the_chunk_depends_on_it(server):
    client = PolicyClient(server.url)
    prefix = np.random.default_rng(1).normal(size=(5, layout.DIM))
    answer = client.infer(observation(action_prefix=prefix, prefix_length=3))
    assert answer["prefix_length"] == 3
    np.testing.assert_array_equal(answer["actions"][:3], prefix[:3].astype(np.float32))
    # the rest is sampled with the prefix pinned: another prefix, another continuation (same noise draw order)
    other = ServedPolicy(server.policy.checkpoint, prompt=PROMPT)
    again = ServedPolicy(server.policy.checkpoint, prompt=PROMPT)
    a = other.infer(observation(action_prefix=prefix, prefix_length=3))["actions"]
    b = again.infer(observation(action_prefix=prefix + 1.0, prefix_length=3))["actions"]
    assert np.abs(a[3:] - b[3:]).max() > 1e-3
    client.close()


def test_hwc_chw_float_and_jpeg_images_are_read_alike(served):
    rgb = np.random.default_rng(2).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_image("top", rgb.transpose(2, 0, 1)), rgb)
    np.testing.assert_array_equal(decode_image("top", rgb.astype(np.float32) / 255.0), rgb)
    smooth = cv2.GaussianBlur(rgb, (0, 0), 4)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(smooth, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    decoded = decode_image("top", jpeg.tobytes())
    assert decoded.shape == smooth.shape and np.abs(decoded.astype(int) - smooth).mean() < 3
    # openpi's ALOHA names for the cameras are accepted too
    aloha = {"cam_high": rgb, "cam_left_wrist": rgb.transpose(2, 0, 1), "cam_right_wrist": jpeg.tobytes()}
    parsed, prompt, prefix = parse_observation({"images": aloha, "state": np.zeros(14)}, PROMPT)
    assert set(parsed["images"]) == set(layout.CAMERA_ROLES) and prompt == PROMPT and prefix is None


@pytest.mark.parametrize(("message", "says"), [
    ({"images": {}, "state": np.zeros(14)}, "no 'top' camera"),
    ({**observation(), "state": np.zeros(7)}, "'state': expected 14"),
    ({**observation(), "prompt": ""}, "'prompt'"),
    ({**observation(), "action_prefix": np.zeros((3, 5))}, "'action_prefix'"),
    ({**observation(), "action_prefix": np.zeros((3, 14)), "prefix_length": 4}, "'prefix_length'"),
    ({**observation(), "action_prefix": np.zeros((30, 14))}, "at most 29"),
    ({"images": {"top": b"not a jpeg", "left": 0, "right": 0}, "state": np.zeros(14)}, "not a JPEG"),
    ([1, 2, 3], "expected a map"),
])
def test_a_malformed_observation_gets_a_text_frame_and_the_connection_keeps_serving(server, message, says):
    with connect(server.url) as ws:
        wire.unpackb(ws.recv(timeout=10))  # metadata
        ws.send(wire.packb(message))
        error = ws.recv(timeout=10)
        assert isinstance(error, str) and says in error
        ws.send(b"\xc1 not msgpack")
        assert "not a msgpack-numpy message" in ws.recv(timeout=10)
        ws.send("a text frame")
        assert "expected a binary msgpack frame" in ws.recv(timeout=10)
        ws.send(wire.packb(observation()))
        assert wire.unpackb(ws.recv(timeout=30))["actions"].shape == (layout.CHUNK, layout.DIM)


def test_our_client_reports_a_refused_observation(server):
    client = PolicyClient(server.url)
    with pytest.raises(PolicyUnavailable, match="refused the observation: bad request: 'state'"):
        client.infer({**observation(), "state": np.zeros(3)})
    client.close()


def test_api_key_is_required_when_set_and_healthz_answers_without_one(served):
    with PolicyServer(served, port=0, api_key="s3cret") as keyed:
        with urllib.request.urlopen(f"http://127.0.0.1:{keyed.port}/healthz", timeout=5) as reply:
            assert reply.status == 200
        with pytest.raises(InvalidStatus) as refused:
            WebsocketClientPolicy(keyed.url)
        assert refused.value.response.status_code == 401
        with pytest.raises(InvalidStatus):
            WebsocketClientPolicy(keyed.url, api_key="wrong")
        client = WebsocketClientPolicy(keyed.url, api_key="s3cret")
        assert client.infer(observation())["actions"].shape == (layout.CHUNK, layout.DIM)


def test_every_request_is_logged_with_its_latency(server, caplog):
    with caplog.at_level(logging.INFO, logger="abc.policy_server"):
        PolicyClient(server.url).infer(observation())
    records = [json.loads(r.getMessage()) for r in caplog.records if r.getMessage().startswith("{")]
    assert records and records[-1]["infer_ms"] > 0 and records[-1]["total_ms"] >= records[-1]["infer_ms"]


def test_a_stalled_server_is_a_deadline_not_a_hang(served):
    class Slow:
        def metadata(self):
            return {}

        def infer(self, message):
            import time

            time.sleep(1.0)
            return {"actions": np.zeros((30, 14)), "prefix_length": 0, "server_timing": {"infer_ms": 1000.0}}

    with PolicyServer(Slow(), port=0) as slow:
        client = PolicyClient(slow.url, timeout=0.2)
        with pytest.raises(PolicyUnavailable, match="did not answer within 0.2 s"):
            client.infer(observation())
        with pytest.raises(PolicyUnavailable, match="missed a deadline"):
            client.infer(observation())
    with pytest.raises(PolicyUnavailable, match="no policy server"):
        PolicyClient(slow.url, connect_timeout=1)
