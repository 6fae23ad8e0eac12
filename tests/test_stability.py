"""The linear stability analysis of the sampled loop against the loop itself.

A small perturbation along one eigenvector of the one-period map, run through the real plant
and controller (nonlinear, error-controlled integration), grows or decays at that mode's
rate: the projection onto the left eigenvector scales by |lambda| per period.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from coflex.controller import Controller, ControllerConfig, Measurements, true_payload_parameters
from coflex.plant import Plant, default_parameters

from coflex import stability


def _at_rest(config: ControllerConfig):
    """Plant and controller at rest in the hold after the motion (an equilibrium)."""
    plant = Plant(default_parameters(modes_per_beam=2))
    controller = Controller(config)
    state = controller.get_state()
    state[4] = round(21.0 / config.sample_period)
    controller.set_state(state)
    out = plant.outputs()
    controller.step(Measurements(out.theta, out.omega, out.strain))
    return plant, controller


def _held(mass: float, **changes) -> ControllerConfig:
    a = true_payload_parameters()
    return ControllerConfig(mode="adaptive", adaptation_gain=(0.0, 0.0, 0.0, 0.0), a_hat_initial=(mass, *a[1:]),
                            **changes)


CASES = {
    # the derivative estimator above its limit: the wrists' light parts swing at the Nyquist rate
    "derivative, m_hat 70 kg: grows": (_held(70.0, estimator="derivative"), lambda m: m.frequency_hz > 249.0),
    # the observer: arm 2's first flexible mode of the chain decays
    "observer, m_hat 15.7 kg: decays": (_held(15.7), lambda m: 6.0 < m.frequency_hz < 10.0),
}


@pytest.mark.parametrize("case", CASES)
def test_a_mode_grows_or_decays_in_the_loop_as_its_eigenvalue_says(case):
    config, chosen = CASES[case]
    plant, controller = _at_rest(config)
    loop = stability.linearize(plant, controller)
    values, left, right = scipy.linalg.eig(loop.matrix, left=True, right=True)
    modes, _ = stability.modes_of(loop)
    mode = next(m for m in modes if chosen(m))
    k = int(np.argmin(np.abs(values - complex(*mode.eigenvalue))))
    equilibrium = stability.loop_state(plant, controller, loop)
    direction = np.real(right[:, k]) / np.abs(right[:, k]).max()
    stability.set_loop_state(plant, controller, loop, equilibrium + 1e-7 * direction)
    projections = []
    samples = 25 if mode.growth_rate > 0 else 500  # growth: out of the linear range after about 30
    for _ in range(samples):
        projections.append(abs(left[:, k].conj() @ (stability.loop_state(plant, controller, loop) - equilibrium)))
        out = plant.outputs()
        command = controller.step(Measurements(out.theta, out.omega, out.strain))
        plant.step(config.sample_period, command.tau)
    # a real eigenvalue: every sample; a complex one: over whole cycles of its envelope
    measured = math.log(projections[-1] / projections[0]) / ((samples - 1) * config.sample_period)
    assert abs(mode.growth_rate) > 1.0
    assert measured == pytest.approx(mode.growth_rate, rel=0.1), (mode, measured)
