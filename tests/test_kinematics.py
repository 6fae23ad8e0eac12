"""Kinematics: the initial configuration of testbed.md and the exact loop closure."""

from __future__ import annotations

import numpy as np
import pytest
from coflex.plant import ConfigurationError, Plant, default_parameters, testbed


def _flexible_forward_kinematics(plant: Plant, theta: np.ndarray, z: np.ndarray):
    """Wrist positions and payload-axis angles of both arms, from joint angles and the beams'
    tip deflections and slopes, written here from testbed.md's conventions."""
    model = plant.model
    results = []
    for arm, (joints, base) in enumerate(zip(testbed.ARM_JOINTS, model.base)):
        position = base.copy()
        angle = 0.0
        for k in range(2):
            body = model.bodies[2 * arm + k]
            angle += theta[joints[k] - 1]
            q = z[model.elastic_slice(2 * arm + k)]
            modes = body.modes
            tip_deflection = modes.evaluate(np.array([modes.length]))[0] @ q if modes.count else 0.0
            tip_slope = modes.evaluate(np.array([modes.length]), 1)[0] @ q if modes.count else 0.0
            axis = np.array([np.cos(angle), np.sin(angle)])
            normal = np.array([-np.sin(angle), np.cos(angle)])
            position = position + (body.base_side.length + modes.length) * axis + tip_deflection * normal
            angle += tip_slope
            position = position + body.far_side.length * np.array([np.cos(angle), np.sin(angle)])
        results.append((position, angle + theta[joints[2] - 1]))
    return results


def test_initial_joint_angles_match_testbed():
    theta = np.degrees(Plant().outputs().theta)
    for joint, expected in testbed.INITIAL_JOINT_ANGLES_DEG.items():
        assert theta[joint - 1] == pytest.approx(expected, abs=1.5e-3), f"theta_{joint}"


def test_initial_elbows_point_outwards():
    plant = Plant(default_parameters(modes_per_beam=0))
    theta = plant.outputs().theta
    elbow_1 = 0.505 * np.array([np.cos(theta[0]), np.sin(theta[0])])
    elbow_2 = np.array([-0.6, 0.0]) + 0.504 * np.array([np.cos(theta[5]), np.sin(theta[5])])
    assert elbow_1 == pytest.approx([0.233, 0.448], abs=1e-3)
    assert elbow_2 == pytest.approx([-0.829, 0.449], abs=1e-3)


@pytest.mark.parametrize("modes", [0, 2, 4])
def test_flexible_forward_kinematics_closes_the_loop(modes):
    plant = Plant(default_parameters(modes_per_beam=modes))
    rng = np.random.default_rng(modes)
    pose = np.array([-0.28, 0.83, 0.07])
    plant.reset(payload_pose=pose, elastic=rng.normal(scale=5e-3, size=4 * modes))
    out = plant.outputs()
    (wrist_3, axis_3), (wrist_4, axis_4) = _flexible_forward_kinematics(plant, out.theta, plant.get_state().z)
    assert np.linalg.norm(wrist_3 - wrist_4) == pytest.approx(0.598, abs=1e-12)
    # arm 1 sees the payload axis from j3 to j4, arm 2 from j4 to j3: phi and phi + pi
    assert np.angle(np.exp(1j * (axis_3 - axis_4 - np.pi))) == pytest.approx(0.0, abs=1e-12)
    assert np.angle(np.exp(1j * (axis_4 - pose[2]))) == pytest.approx(0.0, abs=1e-12)
    assert 0.5 * (wrist_3 + wrist_4) == pytest.approx(pose[:2], abs=1e-12)
    assert np.max(np.abs(out.closure_error)) < 1e-12


def test_closure_holds_over_a_20_s_driven_run():
    plant = Plant(default_parameters(modes_per_beam=2))
    amplitude = np.array([0.5, -0.4, 0.2, -0.2, 0.4, -0.5])
    frequency = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5])
    worst = np.zeros(3)
    for k in range(2000):  # 20 s at 10 ms
        plant.step(0.01, amplitude * np.cos(2 * np.pi * frequency * 0.01 * k))
        out = plant.outputs()
        worst = np.maximum(worst, np.abs(out.closure_error))
        (w3, _), (w4, _) = _flexible_forward_kinematics(plant, out.theta, plant.get_state().z)
        assert np.linalg.norm(w3 - w4) == pytest.approx(0.598, abs=1e-9)
    assert plant.time == pytest.approx(20.0)
    assert np.max(worst[:2]) < 1e-9 and worst[2] < 1e-9
    assert np.ptp([plant.outputs().payload_pose[0], -0.3]) > 1e-3  # it really moved


def test_unreachable_pose_is_rejected():
    with pytest.raises(ConfigurationError, match="outside the workspace"):
        Plant().reset(payload_pose=(-0.3, 1.5, 0.0))


def test_a_kernel_that_only_compiled_code_calls_refuses_a_call_from_python():
    """plant.jit's kernels have no Python wrapper; numba's dispatcher would crash the process on
    such a call, so it raises instead, naming the kernel, and the compiled callers still run."""
    from coflex.plant import kernel

    plant = Plant(default_parameters(modes_per_beam=2))
    with pytest.raises(TypeError, match=r"plant\.kernel\.evaluate is called from compiled code only"):
        kernel.evaluate(None, -1, 1.0, 1.0, plant.get_state().z, plant.get_state().z_rate, None)
    plant.step(0.002, np.zeros(6))  # evaluate, through the compiled integrator
    assert np.all(np.isfinite(plant.outputs().payload_pose)) and plant.time == 0.002
