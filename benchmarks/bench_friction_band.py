"""Where the plant's exponential step refuses a testbed period: the W-method as it is against a
candidate that keeps the joints' friction out of the chain's evaluations.

The testbed setting costs about twice the paper's because the sensed loop's torque chatter keeps
its joints crossing the friction's steep band near rest (docs/benchmarks.md): there the whole-period
exponential step (ETD3RK, plant/exponential.py) is refused and ROS34PW2 takes the period in about
six steps of four full evaluations of the closed chain each. Over one 2 ms period the chain's
configuration barely moves, while the friction's tanh turns from a damper into a constant torque.
The candidate measured here is the same ETD3RK step with that nonlinearity moved into its fast
part, at the configuration of the period's start:

    y' = A y + G psi(C y) + g(y),   G = [0; M_0^-1 J_0^T],   C y = J_0 z',
    psi(w) = tau_f(w) - tau_f(w_0) - tau_f'(w_0) (w - w_0),

A the exponential step's linear part (the elastic modes and the friction's slope at the start),
g the rest, evaluated on the full chain at the method's three nodes as ETD3RK does. Each stage's
linear solve e^{hA}, phi_k(hA) becomes the solution of the small fast system y' = A y + G psi(C y)
+ p(t) (22 coordinates, six tanh), here by scipy's Radau at tight tolerances: a prototype that
measures the method's accuracy and its error estimate, not its speed. A compiled version would
cost the chain's three evaluations plus the fast system's own cheap steps.

For a sample of the refused periods (at the start, during the motion, in the final hold), each
integrated from the plant's own state at the period's start and compared with the plant at
tolerances 1e-4 tighter: the error of the W-method's result and of the candidate's, in the
integrator's scaled norm (1 = the tolerance), the candidate's own estimate, and the share it
would accept (estimate <= 1). Right-hand sides are full evaluations of the chain.

Run: python benchmarks/bench_friction_band.py [--per-window 25]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the benchmarks' own modules
from bench_plant import closed_loop_torques
from coflex.plant import ActuatorModel, Plant, default_parameters

DT = 0.002
WINDOWS = {"start (0-0.5 s)": (5, 250), "motion (10-10.5 s)": (5000, 5250), "hold (20.4-22 s)": (10200, 11000)}
TIGHT = {"rtol": 1e-10, "atol_position": 1e-12, "atol_velocity": 1e-10}


class FrictionFastStep:
    """The candidate step over one period from ``state`` (see the module's docstring)."""

    def __init__(self, actuators: ActuatorModel, state, torque: np.ndarray):
        self.probe = Plant(default_parameters(), actuators)
        self.probe.set_state(state)
        self.torque = torque
        self.n = n = self.probe.dof
        self.actuators = actuators
        self.y0 = np.r_[state.z, state.z_rate]
        mass = self.probe.mass_matrix(state.z)
        self.jacobian = self.probe.joint_jacobian(state.z)
        self.w0 = self.jacobian @ state.z_rate
        damping = self.probe.damping_matrix() + self.jacobian.T @ np.diag(-self.slope(self.w0)) @ self.jacobian
        inverse = np.linalg.inv(mass)
        self.a = np.block([[np.zeros((n, n)), np.eye(n)],
                           [-inverse @ self.probe.stiffness_matrix(), -inverse @ damping]])
        self.g_matrix = np.r_[np.zeros((n, 6)), inverse @ self.jacobian.T]

    def slope(self, w):
        """d tau_f / d omega of the actuator model's friction law (ActuatorModel.friction_torque)."""
        a = self.actuators
        return -(a.coulomb * (1.0 - np.tanh(w / a.friction_velocity) ** 2) / a.friction_velocity + a.viscous)

    def fast(self, y):
        w = self.jacobian @ y[self.n:]
        friction = self.actuators.friction_torque
        return self.a @ y + self.g_matrix @ (friction(w) - friction(self.w0) - self.slope(self.w0) * (w - self.w0))

    def slow(self, y):
        """g(y) = f(y) - the fast part: one full evaluation of the chain."""
        full = np.r_[y[self.n:], self.probe.acceleration(self.torque, y[:self.n], y[self.n:])]
        return full - self.fast(y)

    def solve(self, forcing, duration):
        solution = solve_ivp(lambda t, y: self.fast(y) + forcing(t), (0.0, duration), self.y0, method="Radau",
                             rtol=1e-11, atol=1e-14)
        return solution.y[:, -1]

    def step(self, h: float):
        """ETD3RK's stages (Cox and Matthews 2002) with the fast system solved in place of e^{hA}:
        (the order-3 result, the order-2 one the estimate compares it with)."""
        g0 = self.slow(self.y0)
        g2 = self.slow(self.solve(lambda t: g0, h / 2))
        g3 = self.slow(self.solve(lambda t: 2 * g2 - g0, h))
        quadratic = lambda t: g0 + (4 * g2 - 3 * g0 - g3) * (t / h) + 2 * (g0 - 2 * g2 + g3) * (t / h) ** 2
        linear = lambda t: g0 + 2 * (g2 - g0) * (t / h)
        return self.solve(quadratic, h), self.solve(linear, h)


def scaled(y, reference, n, parameters) -> float:
    """The integrator's norm of y - reference (plant/integrator.py's error_norm, at the reference)."""
    scale = np.r_[parameters.atol_position + parameters.rtol * np.abs(reference[:n]),
                  parameters.atol_velocity + parameters.rtol * np.abs(reference[n:])]
    return float(np.sqrt(np.mean(((y - reference) / scale) ** 2)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-window", type=int, default=25, help="refused periods sampled per window")
    args = parser.parse_args()
    torques = closed_loop_torques("testbed")
    actuators = ActuatorModel.testbed()
    plant = Plant(default_parameters(), actuators)
    tight = Plant(default_parameters(**TIGHT), actuators)
    parameters = plant.parameters
    n = plant.dof
    print("the testbed setting's 22 s adaptive scenario, its torques replayed; refused periods sampled per window\n")
    print(f"{'window':20s} {'refused':>8s} {'W rhs':>6s} {'W error':>16s} {'candidate error':>18s} "
          f"{'its estimate':>13s} {'accepted':>9s} {'worst accepted':>15s}")
    windows = list(WINDOWS.items())
    samples: dict[str, list] = {name: [] for name, _ in windows}
    refused = dict.fromkeys(samples, 0)
    for k, tau in enumerate(torques):
        state = plant.get_state()
        before = plant.counters
        plant.step(DT, tau)
        after = plant.counters
        window = next((name for name, (first, last) in windows if first <= k < last), None)
        if window is None or after["exponential_steps"] > before["exponential_steps"]:
            continue
        refused[window] += 1
        if len(samples[window]) >= args.per_window:
            continue
        tight.set_state(state)
        tight.step(DT, tau)
        reference = np.r_[tight.get_state().z, tight.get_state().z_rate]
        now = plant.get_state()
        w_error = scaled(np.r_[now.z, now.z_rate], reference, n, parameters)
        # with one period of delay, the torque acting over this period is the one applied at its start
        candidate, embedded = FrictionFastStep(actuators, state, state.applied).step(DT)
        samples[window].append((after["rhs_evaluations"] - before["rhs_evaluations"], w_error,
                                scaled(candidate, reference, n, parameters),
                                scaled(candidate, embedded, n, parameters)))
    for name, _ in windows:
        values = np.array(samples[name])
        if not len(values):
            print(f"{name:20s} {refused[name]:8d}   (no refused period)")
            continue
        rhs, w_error, error, estimate = values.T
        print(f"{name:20s} {refused[name]:8d} {np.mean(rhs):6.1f} "
              f"{np.median(w_error):7.2g} / {np.percentile(w_error, 95):6.2g} "
              f"{np.median(error):9.2g} / {np.percentile(error, 95):6.2g} "
              f"{np.median(estimate):13.2g} {np.mean(estimate <= 1.0):9.0%} "
              f"{np.max(error[estimate <= 1.0], initial=0.0):15.2g}")
    print("\nerrors: median / 95th percentile over the sampled periods, in the integrator's scaled norm "
          "(1 = the tolerance); worst accepted: the candidate's largest error where its estimate accepts; "
          "it needs 3 full evaluations per period (2 new and the end's)")


if __name__ == "__main__":
    main()
