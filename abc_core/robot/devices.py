"""The real station's device nodes, each with its driver imported in its own process, from the `robot` extra
(`pip install -e '.[robot]'`): YAM follower arms through I2RT's driver, GELLO leader arms (Dynamixel servos),
RealSense D405 cameras, a USB foot pedal or button (evdev), and a keyboard standing in for the pedal.

Topics: arm/<side>/state (7,) and arms/command (14,) as the follower arms use them; leader/<side>/joints (7,);
camera/<role> {"image"}; pedal {"counts": {button: presses since the node started}} for the BUTTONS (counts, not
events: a reader that sees only the newest message still sees every press)."""

from __future__ import annotations

import os
import select
import termios
import tty

import numpy as np

from abc_core import layout
from abc_core.robot.nodes import Node

BUTTONS = ("toggle", "mark", "end", "estop")  #: start or toggle an intervention; mark a moment; end; e-stop
PEDAL = "pedal"
#: each arm's six joints and gripper in the 14-D vector
SIDE_SLICES = {"left": slice(0, layout.ARM_JOINTS + 1), "right": slice(layout.ARM_JOINTS + 1, layout.DIM)}


def driver(module: str, package: str):
    """Import a device driver, or say which extra brings it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"{module} is not installed: `pip install -e '.[robot]'` (it brings {package})") from exc


class YamArmNode(Node):
    """One YAM follower arm (six joints and the linear gripper) on its CAN channel: publishes its joints, and
    commands the arm's half of the newest arms/command. Options: side (left | right), channel (e.g. can_left)."""

    def setup(self) -> None:
        get_robot = driver("i2rt.robots.get_robot", "dreamscale-i2rt's CAN stack")
        self.side = self.options["side"]
        self.half = SIDE_SLICES[self.side]
        self.robot = get_robot.get_yam_robot(channel=self.options["channel"], zero_gravity_mode=False)
        self.topic = f"arm/{self.side}/state"

    def tick(self) -> None:
        command = self.latest.get("arms/command")
        if command is not None and command.age_s < 0.25:  # a stale command is not replayed: the arm holds
            self.robot.command_joint_pos(np.asarray(command.data, float)[self.half])
        self.publish(self.topic, np.asarray(self.robot.get_joint_pos(), float))

    def close(self) -> None:
        self.robot.close()


class GelloLeaderNode(Node):
    """A GELLO leader arm: seven Dynamixel servos read together; joint angles are (ticks − 2048) · 2π/4096 · sign
    + offset, the gripper servo's ticks mapped from [closed, open] to [0, 1]. Options: side, port (e.g.
    /dev/ttyUSB0), ids (7), signs (6), offsets (6, rad), gripper_ticks ([closed, open]), baud (57600)."""

    PRESENT_POSITION, LENGTH = 132, 4

    def setup(self) -> None:
        sdk = driver("dynamixel_sdk", "dynamixel-sdk")
        o = self.options
        self.ids = [int(i) for i in o["ids"]]
        self.signs = np.asarray(o.get("signs", [1] * 6), float)
        self.offsets = np.asarray(o.get("offsets", [0.0] * 6), float)
        self.gripper_ticks = np.asarray(o["gripper_ticks"], float)
        self.port = sdk.PortHandler(o["port"])
        if not self.port.openPort() or not self.port.setBaudRate(int(o.get("baud", 57600))):
            raise OSError(f"GELLO {o['side']}: cannot open {o['port']}")
        packets = sdk.PacketHandler(2.0)
        self.reader = sdk.GroupSyncRead(self.port, packets, self.PRESENT_POSITION, self.LENGTH)
        for i in self.ids:
            self.reader.addParam(i)
        self.topic = f"leader/{o['side']}/joints"

    def tick(self) -> None:
        if self.reader.txRxPacket() != 0:
            return  # a missed read: publish nothing rather than a stale pose
        ticks = np.array([self.reader.getData(i, self.PRESENT_POSITION, self.LENGTH) for i in self.ids], float)
        ticks[ticks > 2**31] -= 2**32  # two's complement
        joints = (ticks[:6] - 2048) * 2 * np.pi / 4096 * self.signs + self.offsets
        closed, opened = self.gripper_ticks
        grip = float(np.clip((ticks[6] - closed) / (opened - closed), 0.0, 1.0))
        self.publish(self.topic, np.r_[joints, grip])

    def close(self) -> None:
        self.port.closePort()


class D405CameraNode(Node):
    """A RealSense D405's colour stream. Options: role (top | left | right), serial, width (640), height (480)."""

    def setup(self) -> None:
        rs = driver("pyrealsense2", "pyrealsense2")
        o = self.options
        config = rs.config()
        config.enable_device(str(o["serial"]))
        config.enable_stream(rs.stream.color, int(o.get("width", 640)), int(o.get("height", 480)), rs.format.rgb8,
                             int(self.spec.rate_hz))
        self.pipeline = rs.pipeline()
        self.pipeline.start(config)
        self.topic = f"camera/{o['role']}"

    def tick(self) -> None:
        frames = self.pipeline.poll_for_frames()
        if frames:
            color = frames.get_color_frame()
            if color:
                self.publish(self.topic, {"image": np.asanyarray(color.get_data()).copy()})

    def close(self) -> None:
        self.pipeline.stop()


class PedalNode(Node):
    """A USB foot pedal or button box (an evdev input device; such pedals send key presses). Options: device
    (e.g. /dev/input/by-id/...-event-kbd), keys ({evdev key name: button}, default KEY_A toggle, KEY_B mark,
    KEY_C end)."""

    def setup(self) -> None:
        evdev = driver("evdev", "evdev")
        self.ecodes = evdev.ecodes
        self.device = evdev.InputDevice(self.options["device"])
        self.keys = self.options.get("keys", {"KEY_A": "toggle", "KEY_B": "mark", "KEY_C": "end"})
        self.counts = dict.fromkeys(BUTTONS, 0)

    def tick(self) -> None:
        try:
            for event in self.device.read():
                if event.type == self.ecodes.EV_KEY and event.value == 1:  # key down
                    name = self.ecodes.KEY.get(event.code)
                    if isinstance(name, list):
                        name = next((n for n in name if n in self.keys), name[0])
                    if name in self.keys:
                        self.counts[self.keys[name]] += 1
        except BlockingIOError:
            pass
        self.publish(PEDAL, {"counts": self.counts})

    def close(self) -> None:
        self.device.close()


class KeyboardPedalNode(Node):
    """The pedal's buttons on a keyboard, read from a terminal (option tty, default /dev/tty) in raw mode. Options:
    keys ({character: button}, default space toggle, m mark, q end, e e-stop)."""

    def setup(self) -> None:
        self.fd = os.open(self.options.get("tty", "/dev/tty"), os.O_RDONLY | os.O_NONBLOCK)
        self.saved = termios.tcgetattr(self.fd) if os.isatty(self.fd) else None
        if self.saved is not None:
            tty.setcbreak(self.fd)
        self.keys = self.options.get("keys", {" ": "toggle", "m": "mark", "q": "end", "e": "estop"})
        self.counts = dict.fromkeys(BUTTONS, 0)

    def tick(self) -> None:
        while select.select([self.fd], [], [], 0)[0]:
            data = os.read(self.fd, 64)
            if not data:
                break
            for c in data.decode(errors="ignore"):
                if c in self.keys:
                    self.counts[self.keys[c]] += 1
        self.publish(PEDAL, {"counts": self.counts})

    def close(self) -> None:
        if self.saved is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self.saved)
        os.close(self.fd)

