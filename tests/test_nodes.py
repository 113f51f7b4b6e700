"""The node framework: a station's nodes in their own processes over ZMQ PUB/SUB on 127.0.0.1, ticking at their
rates, messages with timestamps and sequence numbers, a station read from YAML, a node that fails to start named
with its error, and a clean stop."""

from __future__ import annotations

import time

import numpy as np
import pytest

from abc_core.robot.nodes import Node, NodeSpec, StationSpec, launch
from abc_core.robot.rate import Rate


class Counter(Node):
    """Publishes its tick count and an array; echoes the newest "in" message it has seen."""

    def setup(self) -> None:
        if self.options.get("fail"):
            raise ValueError("the device is not connected")
        self.n = 0

    def tick(self) -> None:
        self.n += 1
        echo = self.latest.get("in")
        self.publish(self.spec.publishes[0], {"n": self.n, "array": np.arange(3.0) * self.n,
                                              "echo": None if echo is None else echo.data})


COUNTER = f"{__name__}:Counter"  # a node kind of our own, by its import path


def station(**options) -> StationSpec:
    return StationSpec("test", (NodeSpec("fast", COUNTER, 120.0, ("fast/n",), ("in",), options),
                                NodeSpec("slow", COUNTER, 20.0, ("slow/n",), ("in",))),
                       {"me": ("in",)})


def test_nodes_tick_at_their_rates_and_messages_carry_time_and_sequence():
    with launch(station()) as running:
        me = running.client("me", ("fast/n", "slow/n"))
        me.wait_for(("fast/n", "slow/n"), 30)
        first = {t: me.latest[t] for t in ("fast/n", "slow/n")}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            me.publish("in", {"hello": 1})
            me.sub.poll(10)
            me.drain()
        last = {t: me.latest[t] for t in ("fast/n", "slow/n")}
        elapsed = {t: (last[t].t_ns - first[t].t_ns) / 1e9 for t in last}
        rates = {t: (last[t].seq - first[t].seq) / elapsed[t] for t in last}
        assert rates["fast/n"] == pytest.approx(120, rel=0.2) and rates["slow/n"] == pytest.approx(20, rel=0.2)
        assert last["fast/n"].node == "fast" and last["fast/n"].data["n"] == last["fast/n"].seq + 1
        np.testing.assert_array_equal(last["slow/n"].data["array"], np.arange(3.0) * last["slow/n"].data["n"])
        assert last["fast/n"].data["echo"] == {"hello": 1}  # our message reached the node
        assert 0 <= last["fast/n"].age_s < 1.0
        assert all(running.alive().values())
    assert running.stop() == {"fast": 0, "slow": 0}  # stopped cleanly, not killed


def test_a_node_that_fails_to_start_is_named_with_its_error():
    with pytest.raises(RuntimeError, match="node fast failed to start:(.|\n)*the device is not connected"):
        launch(station(fail=True))


def test_a_station_from_yaml_and_its_checks(tmp_path):
    config = tmp_path / "station.yaml"
    config.write_text("""
name: bench
nodes:
  - {name: a, kind: test_nodes:Counter, rate_hz: 30, publishes: [a/n], subscribes: [in]}
clients:
  me: [in]
""")
    spec = StationSpec.from_yaml(config)
    assert spec.nodes[0].publishes == ("a/n",) and spec.publisher_of("in") == "me"
    with pytest.raises(ValueError, match="nobody publishes missing/topic"):
        StationSpec("x", (NodeSpec("a", COUNTER, 30, ("a/n",), ("missing/topic",)),))
    with pytest.raises(ValueError, match="published by both a and b"):
        StationSpec("x", (NodeSpec("a", COUNTER, 30, ("t",)), NodeSpec("b", COUNTER, 30, ("t",))))
    with pytest.raises(ValueError, match="unknown kind 'nope'"):
        StationSpec("x", (NodeSpec("a", "nope", 30, ("t",)),))
    config.write_text("name: broken\nnodes: [{name: a}]\n")
    with pytest.raises(ValueError, match="station.yaml: not a station config"):
        StationSpec.from_yaml(config)


def test_rate_keeps_its_schedule_and_drops_missed_ticks():
    rate = Rate(100.0)
    t0 = time.perf_counter()
    late = [rate.sleep() for _ in range(50)]
    assert time.perf_counter() - t0 == pytest.approx(0.5, abs=0.05)
    assert np.median(late) < 1e-3
    time.sleep(0.05)  # five ticks missed: no burst to catch up
    rate.sleep()
    assert rate.missed >= 4
    t1 = time.perf_counter()
    rate.sleep()
    assert time.perf_counter() - t1 == pytest.approx(0.01, abs=0.005)
