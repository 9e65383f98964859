"""Fly pmrac-mav's controller inside RotorPy (``pip install -e '.[bench]'``).

RotorPy is the Python multirotor simulator a flight-control researcher would
otherwise pick; this bridge shows the library API on a plant that is not ours.
The :class:`PmracRotorPyController` below is a RotorPy controller: it converts
RotorPy's world (x, y, z up) and FLU body frame to NED/FRD, runs the same
``Controller`` the SITL and the companion fly (position loop at 100 Hz,
attitude/rate loop and allocation at 500 Hz, holding the thrusts between
ticks), and returns per-rotor thrusts (RotorPy's ``cmd_motor_thrusts``).

    python examples/rotorpy_bridge.py [--duration S] [--controller hierarchical]

prints the tracking error of a circle in RotorPy for pmrac-mav's controller
and for RotorPy's own SE3 controller.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from pmrac_mav.config.vehicle import RotorConfig, VehicleConfig
from pmrac_mav.controller import Controller
from pmrac_mav.model.effectiveness import moment_map

FLIP = np.array([1.0, -1.0, -1.0])  # (x, y, z-up) world / FLU body  <->  NED-like world / FRD body
ROTORPY_G = 9.81
"""Gravity of RotorPy's plant (``rotorpy.vehicles.multirotor``: ``g = 9.81``), not ours: its hover."""


def vehicle_from_rotorpy(quad_params: dict) -> VehicleConfig:
    """The controller's vehicle model from RotorPy's parameter dictionary.

    RotorPy's rotor drag ``H = -ω K_d v_local`` (``K_d = diag(k_d, k_d, k_z)``)
    is linearised at hover speed ``ω_h`` into the nominal drag of the model:
    ``D_fv = 4 ω_h (k_d, k_d, k_z)`` and, from the hub velocities of a
    rotating body, ``D_tw = ω_h Σ (k_z y², k_z x², k_d (x² + y²))``.  The
    adaptive laws make the plant behave like this nominal model; a model
    without the drag the plant has would make them cancel the plant's own
    damping.
    """
    k_eta = quad_params["k_eta"]
    t_max = k_eta * quad_params["rotor_speed_max"] ** 2
    w_h = (quad_params["mass"] * ROTORPY_G / (4 * k_eta)) ** 0.5
    k_d = quad_params.get("k_d", 0.0)
    k_z = quad_params.get("k_z", 0.0)
    rotors = []
    d_tw = np.zeros(3)
    for name, spin in zip(sorted(quad_params["rotor_pos"]), quad_params["rotor_directions"]):
        x, y, _ = quad_params["rotor_pos"][name]
        # RotorPy: +1 CW, -1 CCW (seen from above); pmrac-mav: +1 CCW
        rotors.append(RotorConfig(x_m=float(x), y_m=float(-y), spin=int(-spin)))
        d_tw += w_h * np.array([k_z * y * y, k_z * x * x, k_d * (x * x + y * y)])
    return VehicleConfig(
        name="rotorpy", mass_kg=quad_params["mass"],
        inertia_kg_m2=(quad_params["Ixx"], quad_params["Iyy"], quad_params["Izz"]),
        rotors=tuple(rotors), kappa_m=quad_params["k_m"] / k_eta, thrust_max_n=t_max,
        thrust_curve_factor=0.0, motor_tau_s=quad_params["tau_m"],
        drag_lin_n_s_m=tuple(float(v) for v in 4.0 * w_h * np.array([k_d, k_d, k_z])),
        drag_rot_n_m_s_rad=tuple(float(v) for v in d_tw),
        source="converted from a RotorPy parameter dictionary",
    )


class PmracRotorPyController:
    """A RotorPy controller (``update(t, state, flat_output)``) backed by pmrac-mav's Controller."""

    def __init__(self, quad_params: dict, architecture: str = "hierarchical",
                 inner_hz: float = 500.0, outer_hz: float = 100.0):
        vehicle = vehicle_from_rotorpy(quad_params)
        self.ctrl = Controller(vehicle, architecture=architecture)
        self.k_eta = quad_params["k_eta"]
        self.W_M = moment_map(vehicle)
        self.inner_dt = 1.0 / inner_hz
        self.outer_dt = 1.0 / outer_hz
        self._t_inner = -np.inf
        self._t_outer = -np.inf
        self._thrust = np.zeros(4)

    def update(self, t, state, flat_output):
        qx, qy, qz, qw = state["q"]                    # RotorPy: [i, j, k, w], FLU -> world
        q_ned = np.array([qw, qx, -qy, -qz])           # conjugation by the x-axis flip
        if t - self._t_outer >= self.outer_dt - 1e-9:
            self._t_outer = t
            yaw = -float(flat_output["yaw"])
            self.ctrl.set_reference(FLIP * flat_output["x"], FLIP * flat_output["x_dot"],
                                    FLIP * flat_output["x_ddot"], yaw)
            self.ctrl.update_outer(t, FLIP * state["x"], FLIP * state["v"], q_ned)
        if t - self._t_inner >= self.inner_dt - 1e-9:
            self._t_inner = t
            self._thrust, _ = self.ctrl.update_inner(t, q_ned, FLIP * state["w"])
        qd = self.ctrl.attitude_setpoint
        thrust = self._thrust.copy()
        return {  # RotorPy reads these for its plots; only cmd_motor_thrusts drives its plant
            "cmd_motor_thrusts": thrust,
            "cmd_motor_speeds": np.sqrt(np.maximum(thrust, 0.0) / self.k_eta),
            "cmd_thrust": float(thrust.sum()),
            "cmd_moment": FLIP * (self.W_M @ thrust),
            "cmd_q": np.array([qd[1], -qd[2], -qd[3], qd[0]]),
            "cmd_w": FLIP * self.ctrl.rate_setpoint,
            "cmd_v": np.zeros(3),
            "cmd_acc": np.zeros(3),
        }


def fly(controller, quad_params, duration_s: float):
    from rotorpy.environments import Environment
    from rotorpy.trajectories.circular_traj import ThreeDCircularTraj
    from rotorpy.vehicles.multirotor import Multirotor

    traj = ThreeDCircularTraj(radius=np.array([1.0, 1.0, 0.0]), freq=np.array([0.2, 0.2, 0.0]))
    # start in hover on the trajectory (RotorPy's default initial state spins the rotors at
    # another vehicle's hover speed and puts the vehicle 1 m off the circle)
    w_hover = (quad_params["mass"] * ROTORPY_G / (4 * quad_params["k_eta"])) ** 0.5
    initial = {"x": np.array(traj.update(0.0)["x"], dtype=float), "v": np.zeros(3),
               "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3), "wind": np.zeros(3),
               "rotor_speeds": np.full(4, w_hover)}
    vehicle = Multirotor(quad_params, initial_state=initial, control_abstraction="cmd_motor_thrusts")
    env = Environment(vehicle=vehicle, controller=controller, trajectory=traj, sim_rate=1000)
    a = time.perf_counter()
    res = env.run(t_final=duration_s, terminate=False, plot=False, animate_bool=False, verbose=False)
    wall = time.perf_counter() - a
    err = np.linalg.norm(res["state"]["x"] - res["flat"]["x"], axis=1)
    settled = res["time"] > 2.0
    return {"rms_m": float(np.sqrt(np.mean(err[settled] ** 2))), "peak_m": float(err[settled].max()),
            "wall_s": wall}


def main() -> None:
    from rotorpy.controllers.quadrotor_control import SE3Control
    from rotorpy.vehicles.px4_sihsim_quadx_params import quad_params

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--controller", default="hierarchical", choices=("baseline", "unified", "hierarchical"))
    args = ap.parse_args()
    ours = fly(PmracRotorPyController(quad_params, args.controller), quad_params, args.duration)
    theirs = fly(SE3Control(quad_params), quad_params, args.duration)
    print(f"circle r = 1 m, 0.2 Hz, {args.duration:.0f} s in RotorPy (errors after 2 s):")
    print(f"  pmrac-mav {args.controller:12s} RMS {ours['rms_m']:.3f} m  peak {ours['peak_m']:.3f} m")
    print(f"  RotorPy SE3Control       RMS {theirs['rms_m']:.3f} m  peak {theirs['peak_m']:.3f} m")


if __name__ == "__main__":
    main()
