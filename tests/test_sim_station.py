"""The simulated YAM station: built from I2RT's wheel, holding and tracking poses, rendering three cameras."""

import numpy as np
import pytest

from abc_core.sim.station import GRIPPER_STROKE, KP, Station, StationConfig, build_spec

HOME = np.zeros(14)
HOME[[1, 8]] = 0.6
HOME[[2, 9]] = 0.6
HOME[[6, 13]] = 1.0


@pytest.fixture(scope="module")
def station():
    s = Station()
    yield s
    s.close()


def test_actuators_have_i2rts_gains(station):
    m = station.model
    assert m.nu == 14
    kp = [m.actuator(f"left_joint{i + 1}").gainprm[0] for i in range(6)]
    assert kp == list(KP)
    assert m.opt.timestep == pytest.approx(1 / 240)


def tcp_drift_after(station, seconds):
    station.reset(HOME)
    start, _ = station.site_pose("tcp_left")
    for _ in range(int(seconds * 30)):
        station.step(HOME)
    return np.linalg.norm(station.site_pose("tcp_left")[0] - start)


def test_gravity_compensation_holds_the_pose(station):
    assert tcp_drift_after(station, 2.0) < 0.005
    spec = build_spec()
    for body in spec.bodies:
        body.gravcomp = 0.0
    sagging = Station(spec=spec)
    assert tcp_drift_after(sagging, 2.0) > 0.01  # the same arms without it sag


def test_joint_targets_are_tracked_and_grippers_map_to_the_finger_stroke(station):
    station.reset(HOME)
    target = HOME.copy()
    target[[0, 7]] = [0.3, -0.3]
    target[3] = 0.4
    target[[6, 13]] = [0.0, 0.5]
    for _ in range(60):
        station.step(target)
    state = station.state()
    assert np.abs(state[[0, 3, 7]] - target[[0, 3, 7]]).max() < 0.03
    assert state[6] == pytest.approx(0.0, abs=0.05) and state[13] == pytest.approx(0.5, abs=0.05)
    finger = station.data.qpos[station.model.joint("right_joint7").qposadr[0]]
    assert finger == pytest.approx(0.5 * GRIPPER_STROKE, abs=0.003)


@pytest.mark.parametrize("profile", ["fast", "quality"])
def test_three_cameras_render_and_see_the_arms_move(profile):
    s = Station(StationConfig(profile=profile, image_size=96))
    s.reset(HOME)
    before = s.render()
    assert set(before) == {"top", "left", "right"}
    assert all(v.shape == (96, 96, 3) and v.dtype == np.uint8 and v.std() > 5 for v in before.values())
    moved = HOME.copy()
    moved[0] = 0.8
    s.set_joints(moved)
    after = s.render()
    assert np.abs(after["top"].astype(int) - before["top"]).mean() > 1  # the top camera sees the left arm turn
    assert s.model.vis.quality.offsamples == (0 if profile == "fast" else 4)
    s.close()


def test_renders_offscreen_without_any_display_setting():
    """A fresh process with no MUJOCO_GL and no DISPLAY: importing abc_core.sim picks the offscreen backend."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")}
    code = ("from abc_core.sim.tasks import make_task\n"
            "from abc_core.sim.station import StationConfig\n"
            "t = make_task('bottles'); s = t.make_station(StationConfig(image_size=32)); t.reset(s, 0)\n"
            "print(sorted((k, v.shape) for k, v in s.render().items()))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "('top', (32, 32, 3))" in out.stdout


def test_light_meshes_keep_the_shape_with_a_few_percent_of_the_triangles():
    from abc_core.sim.meshes import light_mesh, read_stl
    from abc_core.sim.station import model_path

    path = str(model_path().parent / "../../arm/yam/v1/assets/link2.stl")
    vertices, faces = read_stl(path)
    light_vertices, light_faces = light_mesh(path)
    assert len(light_faces) < 0.06 * len(faces)
    assert np.abs(light_vertices.min(0) - vertices.min(0)).max() < 0.004  # the bounding box within 4 mm
    assert np.abs(light_vertices.max(0) - vertices.max(0)).max() < 0.004


def test_profiles_draw_the_same_scene_with_the_same_physics():
    moved = HOME.copy()
    moved[[0, 3, 7]] = [0.4, 0.5, -0.3]
    states, images = {}, {}
    for profile in ("fast", "quality"):
        s = Station(StationConfig(profile=profile, image_size=64))
        s.reset(HOME)
        for _ in range(20):
            s.step(moved)
        states[profile], images[profile] = s.data.qpos.copy(), s.render()["top"].astype(int)
        s.close()
    assert np.array_equal(states["fast"], states["quality"])  # the light twins neither collide nor weigh
    assert np.abs(images["fast"] - images["quality"]).mean() < 12  # and look like the real meshes
