"""chess: set up the chess pieces on the board. The pieces stand beside the board, each on the side of the arm
nearest its home square on the back rank; +1 per piece standing upright, let go of, on a home square of its kind
(either rook on a1 or h1, as a person setting up a board would count it); 180 s. Variant `pieces=` (1 to 8, default
4): the back rank filled from the corners inwards (a, h, b, g, ...)."""

from __future__ import annotations

import mujoco
import numpy as np

from abc_core.sim.station import CENTRE_Y, SIDES, TABLE_TOP, Station
from abc_core.sim.tasks.base import Rubric, SimTask, at_rest, set_free_pose, spaced_spot, touching_pads

SQUARE = 0.034  #: side of a square (m)
BOARD_CENTRE = (0.46, CENTRE_Y)
BOARD_THICKNESS = 0.006
BOARD_TOP = TABLE_TOP + BOARD_THICKNESS
FILES = "abcdefgh"  # a on the left arm's side (+y), as white sees the board from the robot
BACK_RANK = ("rook", "knight", "bishop", "queen", "king", "bishop", "knight", "rook")
FILL_ORDER = "ahbgcfde"  # which files `pieces=N` sets up: from the corners inwards
PIECE_RADIUS = 0.011  # every piece's widest radius: the pads close on any of them alike
# kind -> (height of the body (m), mass (kg), colour)
PIECES = {"rook": (0.042, 0.03, [0.85, 0.2, 0.2, 1]), "knight": (0.048, 0.03, [0.95, 0.6, 0.1, 1]),
          "bishop": (0.052, 0.03, [0.2, 0.6, 0.25, 1]), "queen": (0.058, 0.035, [0.55, 0.3, 0.8, 1]),
          "king": (0.062, 0.035, [0.2, 0.4, 0.85, 1])}
# pieces start beside the board on their arm's side (|y - centre| beyond the board's half width), within reach
SPAWN_X = (0.24, 0.46)
SPAWN_Y = (0.19, 0.34)  # distance from the board's centre line
SPACING = 0.05  # least distance between two pieces' centres at the start
UPRIGHT_DEG, RESTING = 15.0, 0.004


def square_centre(file: str, rank: int = 1) -> np.ndarray:
    """World xy of a square's centre (rank 1 nearest the robot)."""
    f = FILES.index(file)
    return np.array([BOARD_CENTRE[0] + (rank - 4.5) * SQUARE, BOARD_CENTRE[1] + (3.5 - f) * SQUARE])


class Chess(SimTask):
    name = "chess"
    prompt = "set up the chess pieces on the board"
    time_limit_s = 180.0
    stall_s = 31.0  # 1.5 x the experts' longest wait for a gain, 20.3 s (bench.sim, 3 styles x 4 seeds)
    category = "fine-pick-and-place"

    def __init__(self, pieces: int = 4):
        if not 1 <= pieces <= 8:
            raise ValueError(f"pieces {pieces}: expected 1 to 8")
        self.pieces = pieces
        self.files = FILL_ORDER[:pieces]  # piece i's home file

    def kind(self, i: int) -> str:
        return BACK_RANK[FILES.index(self.files[i])]

    def arm(self, i: int) -> str:
        """The arm on whose side piece i starts (the side of its home square)."""
        return SIDES[0] if FILES.index(self.files[i]) < 4 else SIDES[1]

    def add_objects(self, spec: mujoco.MjSpec) -> None:
        box, cylinder, sphere = mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_SPHERE
        # a piece pinched round its stem creeps down through the pads with pyramidal friction cones (as a plate does
        # in dishrack); elliptic cones with a high impratio hold it
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10
        board = spec.worldbody.add_body(name="board", pos=[*BOARD_CENTRE, TABLE_TOP])
        half = 4 * SQUARE
        board.add_geom(type=box, size=[half + 0.01, half + 0.01, BOARD_THICKNESS / 2], pos=[0, 0, BOARD_THICKNESS / 2],
                       rgba=[0.25, 0.18, 0.12, 1], friction=[1.0, 0.02, 0.002])
        for rank in range(8):
            for file in range(8):
                if (rank + file) % 2:  # the light squares drawn on the dark board (drawn only)
                    board.add_geom(type=box, size=[SQUARE / 2, SQUARE / 2, 0.0005], contype=0, conaffinity=0,
                                   pos=[(rank - 3.5) * SQUARE, (3.5 - file) * SQUARE, BOARD_THICKNESS + 0.0005],
                                   rgba=[0.92, 0.86, 0.72, 1])
        surface = dict(friction=[1.0, 0.02, 0.002], condim=6)
        for i in range(self.pieces):
            kind = self.kind(i)
            height, mass, rgba = PIECES[kind]
            # body frame: origin at the centre of the base, z up the piece
            body = spec.worldbody.add_body(name=f"piece{i}", pos=[0, 0, 1])
            body.add_freejoint(name=f"piece{i}")
            stem = height - 0.012
            body.add_geom(type=cylinder, size=[PIECE_RADIUS, stem / 2, 0], pos=[0, 0, stem / 2], mass=0.8 * mass,
                          rgba=rgba, **surface)
            top = dict(mass=0.2 * mass, rgba=rgba, **surface)
            if kind == "rook":  # a crenellated crown: four merlons
                for a in np.arange(4) * np.pi / 2:
                    body.add_geom(type=box, size=[0.0035, 0.0035, 0.006], pos=[0.007 * np.cos(a), 0.007 * np.sin(a),
                                                                             stem + 0.006], **top)
            elif kind == "knight":  # a head leaning forward
                body.add_geom(type=box, size=[0.010, 0.005, 0.006], pos=[0.002, 0, stem + 0.005],
                              quat=[np.cos(0.3), 0, np.sin(0.3), 0], **top)
            elif kind == "bishop":  # a mitre
                body.add_geom(type=sphere, size=[0.009, 0, 0], pos=[0, 0, stem + 0.004], **top)
            elif kind == "queen":  # a ball crown
                body.add_geom(type=sphere, size=[0.010, 0, 0], pos=[0, 0, stem + 0.003], **top)
            else:  # the king: a cross
                body.add_geom(type=box, size=[0.003, 0.003, 0.006], pos=[0, 0, stem + 0.006], **top)
                body.add_geom(type=box, size=[0.003, 0.007, 0.003], pos=[0, 0, stem + 0.007], **top)

    def place(self, station: Station, rng: np.random.Generator) -> None:
        placed: list[np.ndarray] = []
        for i in range(self.pieces):
            xy = spaced_spot(rng, self.arm(i), SPAWN_X, SPAWN_Y, placed, SPACING, f"piece {i}")
            placed.append(xy)
            yaw = rng.uniform(-np.pi, np.pi)
            set_free_pose(station, f"piece{i}", [*xy, TABLE_TOP + 0.0005], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])

    def piece(self, station: Station, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The centre of a piece's base and its axis."""
        body = station.data.body(f"piece{i}")
        return body.xpos.copy(), body.xmat.reshape(3, 3)[:, 2].copy()

    def home_squares(self, i: int) -> list[np.ndarray]:
        """The centres of the back-rank squares where piece i's kind belongs."""
        return [square_centre(f) for f, kind in zip(FILES, BACK_RANK, strict=True) if kind == self.kind(i)]

    def on_home_square(self, station: Station, i: int) -> bool:
        """Upright, its centre inside a home square of its kind, resting on the board, at rest, let go of."""
        base, axis = self.piece(station, i)
        return (axis[2] >= np.cos(np.radians(UPRIGHT_DEG)) and abs(base[2] - BOARD_TOP) < RESTING
                and any(np.all(np.abs(base[:2] - c) < SQUARE / 2) for c in self.home_squares(i))
                and at_rest(station, f"piece{i}") and not touching_pads(station, f"piece{i}"))

    def rubric(self, station: Station) -> Rubric:
        return Rubric({f"{self.kind(i)} for {self.files[i]}1 placed": int(self.on_home_square(station, i))
                       for i in range(self.pieces)}, self.pieces)
