"""A station as decentralised nodes, as ABC's robot framework runs one: a process per device (arms, cameras, leader
arms, a pedal), each ticking at its own rate and publishing what it measures on ZMQ PUB sockets; whoever needs a
topic subscribes to the node that publishes it. There is no broker: the launcher gives every publisher an
endpoint and every node the endpoints of the topics it reads.

A message is two frames: the topic, then msgpack-numpy (`abc_core.robot.wire`) of {"t_ns": the publisher's clock
(time.time_ns) when sent, "seq": its count on that topic, "node": the publisher, "data": the payload}."""

from __future__ import annotations

import multiprocessing
import socket
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
import zmq

from abc_core.robot import wire
from abc_core.robot.rate import SPIN_S, Rate


@dataclass(frozen=True)
class Message:
    topic: str
    t_ns: int
    seq: int
    node: str
    data: object

    @property
    def age_s(self) -> float:
        return (time.time_ns() - self.t_ns) / 1e9


@dataclass(frozen=True)
class NodeSpec:
    name: str
    kind: str  #: a key of NODE_KINDS, or "module:Class" of a Node of your own
    rate_hz: float
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    options: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "publishes", tuple(self.publishes))
        object.__setattr__(self, "subscribes", tuple(self.subscribes))
        if self.rate_hz <= 0:
            raise ValueError(f"node {self.name}: rate {self.rate_hz} Hz, expected > 0")


@dataclass(frozen=True)
class StationSpec:
    """A station's nodes, and the topics its in-process clients (the deployment loop) publish."""

    name: str
    nodes: tuple[NodeSpec, ...]
    clients: dict[str, tuple[str, ...]] = field(default_factory=dict)  #: client name -> topics it publishes
    host: str = "127.0.0.1"

    def __post_init__(self):
        owners: dict[str, str] = {}
        publishers = [(n.name, n.publishes) for n in self.nodes] + list(self.clients.items())
        for name, topics in publishers:
            for topic in topics:
                if topic in owners:
                    raise ValueError(f"station {self.name}: topic {topic!r} published by both {owners[topic]} and "
                                     f"{name}")
                owners[topic] = name
        for node in self.nodes:
            if node.kind not in NODE_KINDS and ":" not in node.kind:
                raise ValueError(f"station {self.name}, node {node.name}: unknown kind {node.kind!r}; available: "
                                 f"{', '.join(sorted(NODE_KINDS))}, or module:Class")
            missing = [t for t in node.subscribes if t not in owners]
            if missing:
                raise ValueError(f"station {self.name}, node {node.name}: nobody publishes {', '.join(missing)}")

    @classmethod
    def from_yaml(cls, path: Path) -> StationSpec:
        raw = yaml.safe_load(Path(path).read_text())
        try:
            nodes = tuple(NodeSpec(**n) for n in raw["nodes"])
            clients = {k: tuple(v) for k, v in (raw.get("clients") or {}).items()}
            return cls(raw["name"], nodes, clients, raw.get("host", "127.0.0.1"))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{path}: not a station config ({exc}); expected name, nodes (name, kind, rate_hz, "
                             f"publishes, subscribes, options) and clients") from exc

    def publisher_of(self, topic: str) -> str:
        for name, topics in [(n.name, n.publishes) for n in self.nodes] + list(self.clients.items()):
            if topic in topics:
                return name
        raise KeyError(f"station {self.name}: nobody publishes {topic!r}")


def free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class Endpoint:
    """One participant's sockets: a PUB bound to its own address, a SUB connected to the publishers it reads."""

    def __init__(self, name: str, bind: str | None, connect: dict[str, str], topics: tuple[str, ...]):
        self.name, self.context = name, zmq.Context.instance()
        self.pub = None
        if bind is not None:
            self.pub = self.context.socket(zmq.PUB)
            self.pub.setsockopt(zmq.LINGER, 0)
            self.pub.setsockopt(zmq.SNDHWM, 4)  # a slow reader gets the newest messages, never a backlog
            self.pub.bind(bind)
        self.sub = self.context.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.RCVHWM, 4)
        for address in sorted(set(connect.values())):
            self.sub.connect(address)
        for topic in topics:
            self.sub.setsockopt(zmq.SUBSCRIBE, topic.encode())
        self.topics = set(topics)
        self.latest: dict[str, Message] = {}
        self.received: dict[str, int] = dict.fromkeys(topics, 0)
        self._seq: dict[str, int] = {}

    def publish(self, topic: str, data: object) -> None:
        seq = self._seq[topic] = self._seq.get(topic, -1) + 1
        payload = wire.packb({"t_ns": time.time_ns(), "seq": seq, "node": self.name, "data": data})
        self.pub.send_multipart([topic.encode(), payload], copy=False)

    def drain(self) -> None:
        """Take every message waiting; keep the newest per topic."""
        while True:
            try:
                topic, payload = self.sub.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            name = topic.decode()
            if name not in self.topics:  # a prefix match of another topic
                continue
            m = wire.unpackb(payload)
            self.latest[name] = Message(name, m["t_ns"], m["seq"], m["node"], m["data"])
            self.received[name] += 1

    def wait_for(self, topics: tuple[str, ...], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while missing := [t for t in topics if t not in self.latest]:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.name}: nothing on {', '.join(missing)} within {timeout_s:.0f} s")
            self.sub.poll(50)
            self.drain()

    def close(self) -> None:
        for s in (self.pub, self.sub):
            if s is not None:
                s.close()


class Node:
    """A device's process: `setup()` once, then `tick()` at `rate_hz` (sleep, then a busy-spin to the tick) with
    the newest message of each subscribed topic in `self.latest`; `close()` at the end. Subclasses publish with
    `self.publish(topic, data)`."""

    def __init__(self, spec: NodeSpec, endpoint: Endpoint):
        self.spec, self.endpoint = spec, endpoint
        self.options = dict(spec.options)

    @property
    def latest(self) -> dict[str, Message]:
        return self.endpoint.latest

    def publish(self, topic: str, data: object) -> None:
        self.endpoint.publish(topic, data)

    def setup(self) -> None: ...

    def tick(self) -> None: ...

    def close(self) -> None: ...

    def run(self, stop: Callable[[], bool], spin_s: float = SPIN_S) -> dict:
        """Tick until `stop()`; returns the tick timing (each period's error against the rate, in seconds)."""
        rate = Rate(self.spec.rate_hz, spin_s)
        lateness = []
        while not stop():
            lateness.append(rate.sleep())
            self.endpoint.drain()
            self.tick()
        return {"ticks": len(lateness), "missed": rate.missed, "late_p99_s": float(np.percentile(lateness, 99))
                if lateness else 0.0}


#: node kind -> "module:Class"; imported in the node's own process, so a device's driver loads only where it runs
NODE_KINDS = {
    "sim-arms": "abc_core.robot.sim_nodes:SimArmsNode",
    "sim-camera": "abc_core.robot.sim_nodes:SimCameraNode",
    "sim-leader": "abc_core.robot.sim_nodes:SimLeaderNode",
    "yam-arm": "abc_core.robot.devices:YamArmNode",
    "gello-leader": "abc_core.robot.devices:GelloLeaderNode",
    "d405-camera": "abc_core.robot.devices:D405CameraNode",
    "pedal": "abc_core.robot.devices:PedalNode",
    "keyboard-pedal": "abc_core.robot.devices:KeyboardPedalNode",
}


def node_class(kind: str) -> type[Node]:
    import importlib

    module, _, name = NODE_KINDS.get(kind, kind).partition(":")
    return getattr(importlib.import_module(module), name)


def _node_main(spec: NodeSpec, bind: str, connect: dict[str, str], stop, ready, spin_s: float) -> None:
    endpoint = None
    try:
        endpoint = Endpoint(spec.name, bind, connect, spec.subscribes)
        node = node_class(spec.kind)(spec, endpoint)
        node.setup()
        ready.put((spec.name, None))
        try:
            node.run(stop.is_set, spin_s)
        finally:
            node.close()
    except BaseException:
        ready.put((spec.name, traceback.format_exc()))
    finally:
        if endpoint is not None:
            endpoint.close()


class Launched:
    """A running station: its node processes, and `client(name)` endpoints for in-process participants."""

    def __init__(self, spec: StationSpec, addresses: dict[str, str], processes: dict, stop, spin_s: float):
        self.spec, self.addresses, self.processes, self._stop = spec, addresses, processes, stop
        self.spin_s = spin_s
        self._clients: list[Endpoint] = []

    def client(self, name: str, subscribes: tuple[str, ...]) -> Endpoint:
        """An endpoint in this process: it publishes the topics `clients[name]` lists and reads `subscribes`."""
        if name not in self.spec.clients:
            raise KeyError(f"station {self.spec.name}: no client {name!r}; clients: {', '.join(self.spec.clients)}")
        connect = {t: self.addresses[self.spec.publisher_of(t)] for t in subscribes}
        endpoint = Endpoint(name, self.addresses[name], connect, tuple(subscribes))
        self._clients.append(endpoint)
        return endpoint

    def alive(self) -> dict[str, bool]:
        return {name: p.is_alive() for name, p in self.processes.items()}

    def stop(self, timeout_s: float = 5.0) -> dict[str, int | None]:
        """Ask every node to stop, wait, kill what does not; returns each node's exit code."""
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        for p in self.processes.values():
            p.join(max(0.0, deadline - time.monotonic()))
        for p in self.processes.values():
            if p.is_alive():
                p.kill()
                p.join(2)
        for c in self._clients:
            c.close()
        return {name: p.exitcode for name, p in self.processes.items()}

    def __enter__(self) -> Launched:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def launch(spec: StationSpec, ready_timeout_s: float = 60.0, spin_s: float = SPIN_S) -> Launched:
    """Start every node of `spec` in its own process (forkserver: fresh interpreters, no inherited GL or ZMQ
    state) and wait until each has set up; a node that fails to set up stops the whole station, with its error."""
    host = spec.host
    names = [n.name for n in spec.nodes] + list(spec.clients)
    addresses = {name: f"tcp://{host}:{free_port(host)}" for name in names}
    context = multiprocessing.get_context("forkserver")
    stop, ready = context.Event(), context.Queue()
    processes = {}
    for node in spec.nodes:
        connect = {t: addresses[spec.publisher_of(t)] for t in node.subscribes}
        p = context.Process(target=_node_main, args=(node, addresses[node.name], connect, stop, ready, spin_s),
                            name=f"node-{node.name}", daemon=True)
        p.start()
        processes[node.name] = p
    launched = Launched(spec, addresses, processes, stop, spin_s)
    pending = set(processes)
    deadline = time.monotonic() + ready_timeout_s
    try:
        while pending:
            try:
                name, error = ready.get(timeout=max(0.1, deadline - time.monotonic()))
            except Exception:  # queue.Empty
                raise TimeoutError(f"station {spec.name}: nodes {', '.join(sorted(pending))} not ready within "
                                   f"{ready_timeout_s:.0f} s") from None
            if error is not None:
                raise RuntimeError(f"station {spec.name}: node {name} failed to start:\n{error}")
            pending.discard(name)
    except BaseException:
        launched.stop()
        raise
    return launched
