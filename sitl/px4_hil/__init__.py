"""The plant as PX4's external simulator (PX4's MAVLink simulator API, TCP 4560).

Real PX4 SITL (EKF2, commander, failsafes, its own mixer) flies on this
project's physics, faults and wind: the simulator sends ``HIL_SENSOR``
(IMU, magnetometer, barometer; its ``time_usec`` drives PX4's lockstep
clock), ``HIL_GPS`` and ``HIL_STATE_QUATERNION``; PX4 answers every sensor
sample with ``HIL_ACTUATOR_CONTROLS`` and the plant steps only then.

- :mod:`.sensors` — what PX4's estimator needs from the plant's truth.
- :mod:`.messages` — MAVLink 2 framing of the HIL messages (pymavlink).
- :mod:`.airframe` — PX4 parameters for a vehicle file (``PX4_PARAM_*``
  overrides or an airframe file) and the PX4-to-project rotor map.
- :mod:`.simulator` — the lockstep loop, timeline, truth log, injection port.
- :mod:`.px4` — starting/stopping a PX4 SITL build on the plant, and a small
  MAVLink client (arm, take-off, EKF2 status) for PX4-flown checks.
- :mod:`.flight` — one flight of real PX4 on the plant with PX4's own
  controllers: hover error, EKF2 health, real-time factor.
- :mod:`.defaults` — ports; :mod:`.cli` — ``pmrac-mav px4sim``.
"""
