"""`abc serve-policy`: a checkpoint behind openpi's policy protocol, so openpi's `WebsocketClientPolicy`, the ABC/YAM
tooling and RoboArena clients can drive it, as can our own deployment loop.

The protocol: a websocket whose every frame is msgpack-numpy (`abc_core.robot.wire`). On connect the server sends
its metadata; then each binary frame is an observation

    {"images": {role: (H, W, 3) | (3, H, W) uint8, or JPEG/PNG bytes}, "state": (14,), "prompt": str,
     optionally "action_prefix": (P, 14) and "prefix_length": d <= P}

answered by {"actions": (chunk, 14) float32, "prefix_length": d, "server_timing": {"infer_ms": ...}}: absolute
joint targets, grippers in [0, 1] with 0 closed, the first d of them the prefix as sent (inference-time RTC:
the actions the robot executes while this chunk is computed). A malformed observation is answered by a text
frame saying what is wrong, and the connection keeps serving. `GET /healthz` answers 200 without a websocket. With
an api key, a connection must send `Authorization: Api-Key <key>`."""

from __future__ import annotations

import hmac
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path

import cv2
import numpy as np
import torch
from websockets.sync.server import Server, ServerConnection, serve

from abc_core import layout
from abc_core.eval.runner import estimate_environment, sample_chunk, to_joints
from abc_core.robot import wire
from abc_core.sim.tool_space import tool_space

log = logging.getLogger("abc.policy_server")

#: the camera keys clients use for each of our roles: ours, the cache's, openpi's ALOHA and DROID-style names
ROLE_ALIASES = {
    "top": ("top", "top-camera", "cam_high", "base_0_rgb", "exterior_image_1_left"),
    "left": ("left", "left-wrist-camera", "cam_left_wrist", "left_wrist_0_rgb"),
    "right": ("right", "right-wrist-camera", "cam_right_wrist", "right_wrist_0_rgb", "wrist_image_left"),
}


class BadRequest(ValueError):
    """An observation the server cannot act on; its message goes back to the client as a text frame."""


def decode_image(role: str, value: object) -> np.ndarray:
    """(H, W, 3) uint8 RGB from HWC or CHW arrays (uint8, or floats in [0, 1]) or encoded JPEG/PNG bytes."""
    if isinstance(value, bytes | bytearray):
        decoded = cv2.imdecode(np.frombuffer(value, np.uint8), cv2.IMREAD_COLOR)
        if decoded is None:
            raise BadRequest(f"images[{role!r}]: {len(value)} bytes that are not a JPEG or PNG image")
        return cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB)
    if not isinstance(value, np.ndarray):
        raise BadRequest(f"images[{role!r}]: expected an array or JPEG bytes, got {type(value).__name__}")
    image = value
    if image.ndim == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
        image = image.transpose(1, 2, 0)  # CHW
    if image.ndim != 3 or image.shape[-1] != 3:
        raise BadRequest(f"images[{role!r}]: shape {value.shape}, expected (H, W, 3) or (3, H, W)")
    if image.dtype.kind == "f":
        if not np.isfinite(image).all():
            raise BadRequest(f"images[{role!r}]: non-finite pixel values")
        image = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise BadRequest(f"images[{role!r}]: dtype {image.dtype}, expected uint8 (or floats in [0, 1])")
    return np.ascontiguousarray(image)


def parse_observation(message: object, default_prompt: str | None) -> tuple[dict, str, np.ndarray | None]:
    """(observation for `sample_chunk`, prompt, action prefix (d, 14) or None) from a client's message."""
    if not isinstance(message, dict):
        raise BadRequest(f"expected a map (images, state, prompt), got {type(message).__name__}")
    images = message.get("images")
    if not isinstance(images, dict):
        raise BadRequest(f"'images': expected a map of camera role to image, got {type(images).__name__}")
    views = {}
    for role, aliases in ROLE_ALIASES.items():
        key = next((k for k in aliases if k in images), None)
        if key is None:
            raise BadRequest(f"images: no {role!r} camera (any of {', '.join(aliases)}); got {', '.join(images)}")
        views[role] = decode_image(role, images[key])
    try:
        state = np.asarray(message.get("state"), dtype=np.float64)
    except (TypeError, ValueError):
        state = np.zeros(0)
    if state.shape != (layout.DIM,) or not np.isfinite(state).all():
        raise BadRequest(f"'state': expected {layout.DIM} finite numbers ({', '.join(layout.JOINT_NAMES)}), got "
                         f"shape {state.shape}")
    prompt = message.get("prompt", default_prompt)
    if not isinstance(prompt, str) or not prompt.strip():
        raise BadRequest("'prompt': expected the task's instruction as a non-empty string")
    prefix = message.get("action_prefix")
    if prefix is not None:
        prefix = np.asarray(prefix, dtype=np.float64)
        if prefix.ndim != 2 or prefix.shape[1] != layout.DIM or not np.isfinite(prefix).all():
            raise BadRequest(f"'action_prefix': expected (P, {layout.DIM}) finite joint targets, got {prefix.shape}")
        length = message.get("prefix_length", len(prefix))
        if not isinstance(length, int | np.integer) or not 0 <= length <= len(prefix):
            raise BadRequest(f"'prefix_length' {length!r}: expected an integer from 0 to {len(prefix)}")
        prefix = prefix[: int(length)] if length else None
    return {"images": views, "state": state}, prompt, prefix


@dataclass
class ServedPolicy:
    """A loaded checkpoint answering observations; requests are served one at a time (one model, one device)."""

    checkpoint: Path
    prompt: str | None = None  #: used when an observation carries none
    steps: int = 10
    seed: int = 0
    device: str = "cpu"
    compile: bool = False  #: torch.compile the head's velocity (fullgraph), as the paper serves
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def __post_init__(self):
        from abc_core.train.checkpoint import load_checkpoint

        loaded = load_checkpoint(self.checkpoint, map_location=self.device)
        self.policy, self.norm, self.meta = loaded.policy.eval().to(self.device), loaded.norm, loaded.meta
        if self.compile:
            self.policy.velocity = torch.compile(self.policy.velocity, fullgraph=True)
        self.bf16 = self.device.startswith("cuda") and torch.cuda.is_bf16_supported()
        self.generator = torch.Generator().manual_seed(self.seed)
        self.max_prefix = self.policy.config.chunk - 1

    def metadata(self) -> dict:
        c = self.policy.config
        return {
            "policy": f"abc-{c.family}", "checkpoint": str(self.checkpoint), "preset": c.preset,
            "action_horizon": c.chunk, "action_dim": layout.DIM, "action_space": c.action_space, "fps": layout.FPS,
            "cameras": list(ROLE_ALIASES), "image_size": c.image_size, "state_names": list(layout.JOINT_NAMES),
            "gripper": "0 closed, 1 open", "default_prompt": self.prompt or "", "euler_steps": self.steps,
            "max_prefix": self.max_prefix,
            # "start": send the first reply's "environment" back with every later observation of the episode
            "environment_at": c.environment_at if c.environment_input else None,
        }

    def infer(self, message: object) -> dict:
        observation, prompt, prefix = parse_observation(message, self.prompt)
        if prefix is not None and len(prefix) > self.max_prefix:
            raise BadRequest(f"'action_prefix': {len(prefix)} actions, at most {self.max_prefix} fit a "
                             f"{self.policy.config.chunk}-step chunk")
        space = self.policy.config.action_space
        with self._lock, torch.autocast("cuda", torch.bfloat16, enabled=self.bf16):
            t0 = time.perf_counter()
            pinned = None
            if prefix is not None:
                pinned = self.norm.actions.normalize(prefix if space == "joint" else tool_space().poses(prefix))
            environment = self._environment(message, observation)
            chunk = sample_chunk(self.policy, self.norm, observation, prompt, pinned, self.steps, self.generator,
                                 self.device, environment)
            # served as joint targets whatever the policy's space (tool space: inverse kinematics along the chunk)
            actions = to_joints(space, self.norm.actions.unnormalize(chunk.astype(np.float64)), observation["state"])
            infer_ms = (time.perf_counter() - t0) * 1000
        if prefix is not None:
            actions[: len(prefix)] = prefix  # exactly as sent, not through normalize/unnormalize
        reply = {"actions": actions.astype(np.float32), "prefix_length": 0 if prefix is None else len(prefix),
                 "server_timing": {"infer_ms": infer_ms}}
        if environment is not None:
            reply["environment"] = environment.tolist()
        return reply

    def _environment(self, message: dict, observation: dict) -> np.ndarray | None:
        """For a policy that holds where the objects start (environment_at start): the estimate a client sends
        back ('environment', from the reply to its episode's first observation), else this observation's."""
        c = self.policy.config
        if not c.holds_start:
            return None
        sent = message.get("environment")
        if sent is None:
            return estimate_environment(self.policy, observation, self.device)
        try:
            sent = np.asarray(sent, dtype=np.float32)
        except (TypeError, ValueError):
            sent = np.zeros(0)
        if sent.shape != (c.environment_dim,) or not np.isfinite(sent).all():
            raise BadRequest(f"'environment': expected the {c.environment_dim} finite numbers of a previous reply's "
                             f"'environment', got shape {sent.shape}")
        return sent


class PolicyServer:
    """The websocket server around a `ServedPolicy` (or anything with `metadata()` and `infer(message)`); one thread
    per connection. `start()` serves in the background, `serve_forever()` in the caller's thread."""

    def __init__(self, policy, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None):
        self.policy, self.host, self.api_key = policy, host, api_key
        self.requests = 0
        self._server: Server = serve(self._handle, host, port, process_request=self._http, compression=None,
                                     max_size=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _http(self, connection: ServerConnection, request):
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.api_key:
            header = request.headers.get("Authorization", "")
            scheme, _, key = header.partition(" ")
            if scheme.lower() != "api-key" or not hmac.compare_digest(key.strip(), self.api_key):
                log.warning("refused a connection from %s: missing or wrong api key", connection.remote_address)
                return connection.respond(HTTPStatus.UNAUTHORIZED, "a valid 'Authorization: Api-Key <key>' header "
                                                                   "is required\n")
        return None

    def _handle(self, connection: ServerConnection) -> None:
        peer = connection.remote_address
        connection.send(wire.packb(self.policy.metadata()))
        for frame in connection:
            t0 = time.perf_counter()
            try:
                if isinstance(frame, str):
                    raise BadRequest("expected a binary msgpack frame, got text")
                try:
                    message = wire.unpackb(frame)
                except Exception as exc:
                    raise BadRequest(f"not a msgpack-numpy message: {exc}") from exc
                answer = self.policy.infer(message)
            except BadRequest as exc:
                log.warning("request from %s refused: %s", peer, exc)
                connection.send(f"bad request: {exc}")
                continue
            except Exception as exc:  # a bug or a device error: report it, keep serving
                log.exception("request from %s failed", peer)
                connection.send(f"server error: {type(exc).__name__}: {exc}")
                continue
            self.requests += 1
            total_ms = (time.perf_counter() - t0) * 1000
            answer["server_timing"]["total_ms"] = total_ms
            log.info(json.dumps({"peer": f"{peer[0]}:{peer[1]}", "request": self.requests,
                                 "infer_ms": round(answer["server_timing"]["infer_ms"], 2),
                                 "total_ms": round(total_ms, 2), "prefix": answer["prefix_length"]}))
            connection.send(wire.packb(answer))

    def start(self) -> PolicyServer:
        self._thread = threading.Thread(target=self._server.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def stop(self) -> None:
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
