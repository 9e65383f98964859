"""Sensors PX4's EKF2 needs, computed from the plant's truth (seeded noise).

Per ``HIL_SENSOR`` sample (250 Hz) the IMU group (accelerometer specific
force FRD m/s², gyroscope FRD rad/s) is always fresh; the magnetometer
(Gauss, FRD) and the barometer (absolute pressure hPa, pressure altitude m,
temperature °C) are refreshed every :attr:`HilNoise.mag_every` /
:attr:`HilNoise.baro_every` samples and flagged in ``fields_updated`` as
whole groups only then (PX4 checks each group's bits together). GPS at
``250 / gps_every`` Hz: fix 3D, a fixed home, horizontal and vertical error
= first-order Gauss–Markov drift + white noise (the slowly wandering error
of a real receiver), velocity with white noise; ``eph``/``epv`` report the
1-sigma of that error.

Frames and models:

- Magnetic field: fixed, NED, from PX4's own World Magnetic Model tables
  (``src/lib/world_magnetic_model``, WMM-2020 tables dated 2024.41) at the
  default home, so EKF2's declination / inclination / strength checks pass:
  declination 3.406°, inclination 63.157°, 0.48239 Gauss.
- Barometer: ICAO standard atmosphere,
  ``p = 1013.25 (1 − 2.25577e-5 h)^5.25588`` hPa, ``T = 15 − 0.0065 h`` °C,
  ``h`` = home altitude − Down; noise is added to the altitude and mapped to
  pressure, so ``pressure_alt`` and ``abs_pressure`` agree.
- Geodetic position: PX4's azimuthal-equidistant map projection about the
  home (``lib/geo``: ``MapProjection::reproject``), Earth radius 6 371 000 m.

Everything random comes from one ``numpy.random.Generator`` (seeded by the
caller), so a run is reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..streams import EARTH_RADIUS_M, HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG  # noqa: F401  (the one home)

MAG_DECLINATION_DEG = 3.406
MAG_INCLINATION_DEG = 63.157
MAG_STRENGTH_GAUSS = 0.48239
"""PX4's WMM lookup (bilinear on its 10° tables) at the default home."""

SAMPLE_PERIOD_US = 4000
"""HIL_SENSOR period (250 Hz); PX4's lockstep clock advances by exactly this per sample."""

# HIL_SENSOR fields_updated bits (MAVLink HIL_SENSOR_UPDATED_FLAGS), by group
FIELDS_ACCEL = 0x0007
FIELDS_GYRO = 0x0038
FIELDS_MAG = 0x01C0
FIELDS_BARO = 0x1A00      # abs_pressure | pressure_alt | temperature
FIELDS_IMU = FIELDS_ACCEL | FIELDS_GYRO

GPS_FIX_3D = 3
VISION_FRAME_LOCAL_NED = 1        # MAV_FRAME_LOCAL_NED
VISION_ESTIMATOR_TYPE = 2         # MAV_ESTIMATOR_TYPE_VISION: PX4 publishes vehicle_visual_odometry (EKF2 fuses it)
COG_UNKNOWN = 65535
GPS_UTC_EPOCH_US = 1_767_225_600_000_000
"""HIL_GPS time_usec (UTC) at simulated t = 0: 2026-01-01T00:00:00Z (fixed, so runs repeat)."""


def mag_field_ned_gauss() -> np.ndarray:
    """The fixed Earth field at home, NED (Gauss)."""
    d = math.radians(MAG_DECLINATION_DEG)
    i = math.radians(MAG_INCLINATION_DEG)
    h = MAG_STRENGTH_GAUSS * math.cos(i)
    return np.array([h * math.cos(d), h * math.sin(d), MAG_STRENGTH_GAUSS * math.sin(i)])


def pressure_hpa(alt_amsl_m: float) -> float:
    """ICAO standard atmosphere pressure (hPa) at an altitude above mean sea level (m)."""
    return 1013.25 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def temperature_c(alt_amsl_m: float) -> float:
    return 15.0 - 0.0065 * alt_amsl_m


def ned_to_geodetic(north_m: float, east_m: float, down_m: float,
                    lat0_deg: float = HOME_LAT_DEG, lon0_deg: float = HOME_LON_DEG,
                    alt0_m: float = HOME_ALT_M) -> tuple[float, float, float]:
    """(lat deg, lon deg, alt m AMSL) of a local NED point, PX4's map projection."""
    lat0 = math.radians(lat0_deg)
    lon0 = math.radians(lon0_deg)
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = math.sqrt(x * x + y * y)
    if c > 0.0:
        sc, cc = math.sin(c), math.cos(c)
        lat = math.asin(cc * math.sin(lat0) + x * sc * math.cos(lat0) / c)
        lon = lon0 + math.atan2(y * sc, c * math.cos(lat0) * cc - x * math.sin(lat0) * sc)
    else:
        lat, lon = lat0, lon0
    return math.degrees(lat), math.degrees(lon), alt0_m - down_m


@dataclass(frozen=True)
class HilNoise:
    """1-sigma noise of the HIL sensors (per sample) and their rates (in 250 Hz samples)."""

    accel_m_s2: float = 0.05
    gyro_rad_s: float = 0.004
    mag_gauss: float = 0.003
    baro_alt_m: float = 0.08
    gps_h_drift_m: float = 0.25      # Gauss–Markov, horizontal, per axis
    gps_v_drift_m: float = 0.40
    gps_drift_tau_s: float = 30.0
    gps_h_white_m: float = 0.05
    gps_v_white_m: float = 0.10
    gps_vel_m_s: float = 0.05
    mag_every: int = 2               # 125 Hz
    baro_every: int = 5              # 50 Hz
    gps_every: int = 25              # 10 Hz
    satellites: int = 10
    vision_pos_m: float = 0.01       # external-vision / motion-capture position, per axis

    def __post_init__(self):
        for name in ("accel_m_s2", "gyro_rad_s", "mag_gauss", "baro_alt_m", "gps_h_drift_m", "gps_v_drift_m",
                     "gps_h_white_m", "gps_v_white_m", "gps_vel_m_s", "vision_pos_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"sensor noise {name} must be finite and >= 0, got {v!r}")
        if not (math.isfinite(self.gps_drift_tau_s) and self.gps_drift_tau_s > 0.0):
            raise ValueError(f"gps_drift_tau_s must be > 0, got {self.gps_drift_tau_s!r}")
        for name in ("mag_every", "baro_every", "gps_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1 sample")
        if 250.0 / self.gps_every < 2.0:
            raise ValueError(f"GPS rate must be >= 2 Hz (PX4 needs a steady fix), got {250.0 / self.gps_every:g} Hz")
        if self.satellites < 6:
            raise ValueError("PX4 needs >= 6 satellites for a usable fix")

    @classmethod
    def perfect(cls) -> "HilNoise":
        """No noise at all (rates unchanged)."""
        return cls(accel_m_s2=0.0, gyro_rad_s=0.0, mag_gauss=0.0, baro_alt_m=0.0, gps_h_drift_m=0.0,
                   gps_v_drift_m=0.0, gps_h_white_m=0.0, gps_v_white_m=0.0, gps_vel_m_s=0.0, vision_pos_m=0.0)

    @property
    def eph_cm(self) -> int:
        return max(10, int(round(100.0 * math.hypot(self.gps_h_drift_m, self.gps_h_white_m) * math.sqrt(2.0))))

    @property
    def epv_cm(self) -> int:
        return max(10, int(round(100.0 * math.hypot(self.gps_v_drift_m, self.gps_v_white_m))))


class HilSensors:
    """Turns the plant's truth into HIL_SENSOR / HIL_GPS / HIL_STATE_QUATERNION field values."""

    def __init__(self, noise: HilNoise | None = None, rng: np.random.Generator | None = None):
        self.noise = noise or HilNoise()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.mag_ned = mag_field_ned_gauss()
        self.gps_drift = np.zeros(3)
        self._gps_a = math.exp(-(self.noise.gps_every * SAMPLE_PERIOD_US * 1e-6) / self.noise.gps_drift_tau_s)
        n = self.noise
        self._gps_drift_sigma = np.array([n.gps_h_drift_m, n.gps_h_drift_m, n.gps_v_drift_m])
        self._gps_white = np.array([n.gps_h_white_m, n.gps_h_white_m, n.gps_v_white_m])
        # the drift starts in its stationary distribution (a receiver that has been on for a while)
        self.gps_drift[:] = self.rng.standard_normal(3) * self._gps_drift_sigma
        self._mag = np.zeros(3)
        self._baro = (0.0, 0.0, 0.0)

    # ----------------------------------------------------------------- HIL_SENSOR
    def hil_sensor(self, k: int, pos_ned, q_wxyz, omega_frd, accel_frd) -> tuple:
        """``(values, fields_updated)`` of sample ``k``; values in HIL_SENSOR order:
        xacc, yacc, zacc, xgyro, ygyro, zgyro, xmag, ymag, zmag, abs_pressure (hPa),
        diff_pressure, pressure_alt (m), temperature (°C)."""
        n = self.noise
        r = self.rng
        acc = np.asarray(accel_frd, dtype=float) + r.standard_normal(3) * n.accel_m_s2
        gyr = np.asarray(omega_frd, dtype=float) + r.standard_normal(3) * n.gyro_rad_s
        fields = FIELDS_IMU
        if k % n.mag_every == 0:
            w, x, y, z = q_wxyz
            # R_ned_frd^T @ mag_ned (body components of the Earth field)
            m0, m1, m2 = self.mag_ned
            r00 = 1 - 2 * (y * y + z * z)
            r01 = 2 * (x * y - w * z)
            r02 = 2 * (x * z + w * y)
            r10 = 2 * (x * y + w * z)
            r11 = 1 - 2 * (x * x + z * z)
            r12 = 2 * (y * z - w * x)
            r20 = 2 * (x * z - w * y)
            r21 = 2 * (y * z + w * x)
            r22 = 1 - 2 * (x * x + y * y)
            self._mag = np.array([r00 * m0 + r10 * m1 + r20 * m2,
                                  r01 * m0 + r11 * m1 + r21 * m2,
                                  r02 * m0 + r12 * m1 + r22 * m2]) + r.standard_normal(3) * n.mag_gauss
            fields |= FIELDS_MAG
        if k % n.baro_every == 0:
            alt = HOME_ALT_M - float(pos_ned[2]) + float(r.standard_normal()) * n.baro_alt_m
            self._baro = (pressure_hpa(alt), alt, temperature_c(HOME_ALT_M - float(pos_ned[2])))
            fields |= FIELDS_BARO
        vals = (float(acc[0]), float(acc[1]), float(acc[2]), float(gyr[0]), float(gyr[1]), float(gyr[2]),
                float(self._mag[0]), float(self._mag[1]), float(self._mag[2]),
                float(self._baro[0]), 0.0, float(self._baro[1]), float(self._baro[2]))
        return vals, fields

    def gps_due(self, k: int) -> bool:
        return k % self.noise.gps_every == 0

    # ----------------------------------------------------------------- HIL_GPS
    def hil_gps(self, t_s: float, pos_ned, vel_ned) -> dict:
        """HIL_GPS fields (MAVLink units) at simulated time ``t_s``."""
        n = self.noise
        r = self.rng
        a = self._gps_a
        self.gps_drift[:] = a * self.gps_drift + math.sqrt(1.0 - a * a) * self._gps_drift_sigma * r.standard_normal(3)
        err = self.gps_drift + self._gps_white * r.standard_normal(3)
        p = np.asarray(pos_ned, dtype=float) + err
        v = np.asarray(vel_ned, dtype=float) + n.gps_vel_m_s * r.standard_normal(3)
        lat, lon, alt = ned_to_geodetic(p[0], p[1], p[2])
        speed = math.hypot(v[0], v[1])
        cog = COG_UNKNOWN
        if speed > 0.2:
            cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100.0)) % 36000
        return dict(
            time_usec=GPS_UTC_EPOCH_US + int(round(t_s * 1e6)), fix_type=GPS_FIX_3D,
            lat=int(round(lat * 1e7)), lon=int(round(lon * 1e7)), alt=int(round(alt * 1000.0)),
            eph=n.eph_cm, epv=n.epv_cm, vel=min(int(round(speed * 100.0)), 65534),
            vn=_i16(v[0] * 100.0), ve=_i16(v[1] * 100.0), vd=_i16(v[2] * 100.0), cog=cog,
            satellites_visible=n.satellites, id=0, yaw=0)

    # ----------------------------------------------------------------- ODOMETRY (external vision)
    def vision_odometry(self, t_us: int, pos_ned) -> dict:
        """``ODOMETRY`` fields of an external-vision / motion-capture position fix: NED position of
        the truth frame (the plant's origin) + white noise, attitude and velocity not measured (NaN),
        its variance in ``pose_covariance``. PX4's ``simulator_mavlink`` publishes it as
        ``vehicle_visual_odometry`` stamped on arrival (in lockstep: this sample's time)."""
        sd = self.noise.vision_pos_m
        p = np.asarray(pos_ned, dtype=float) + sd * self.rng.standard_normal(3)
        nan = float("nan")
        cov = [nan] * 21
        var = max(sd, 1e-3) ** 2
        cov[0] = cov[6] = cov[11] = var          # x, y, z variances (row-major upper triangle)
        return dict(time_usec=int(t_us), frame_id=VISION_FRAME_LOCAL_NED, child_frame_id=VISION_FRAME_LOCAL_NED,
                    x=float(p[0]), y=float(p[1]), z=float(p[2]), q=[nan, nan, nan, nan],
                    vx=nan, vy=nan, vz=nan, rollspeed=nan, pitchspeed=nan, yawspeed=nan,
                    pose_covariance=cov, velocity_covariance=[nan] * 21, reset_counter=0,
                    estimator_type=VISION_ESTIMATOR_TYPE, quality=100)

    # ----------------------------------------------------------------- HIL_STATE_QUATERNION
    @staticmethod
    def hil_state(t_us: int, pos_ned, vel_ned, q_wxyz, omega_frd, accel_frd) -> dict:
        """Ground truth (exact, no noise) in HIL_STATE_QUATERNION units."""
        lat, lon, alt = ned_to_geodetic(float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]))
        mg = 1000.0 / 9.80665
        return dict(
            time_usec=t_us, attitude_quaternion=[float(v) for v in q_wxyz],
            rollspeed=float(omega_frd[0]), pitchspeed=float(omega_frd[1]), yawspeed=float(omega_frd[2]),
            lat=int(round(lat * 1e7)), lon=int(round(lon * 1e7)), alt=int(round(alt * 1000.0)),
            vx=_i16(vel_ned[0] * 100.0), vy=_i16(vel_ned[1] * 100.0), vz=_i16(vel_ned[2] * 100.0),
            ind_airspeed=0, true_airspeed=0,
            xacc=_i16(accel_frd[0] * mg), yacc=_i16(accel_frd[1] * mg), zacc=_i16(accel_frd[2] * mg))


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(float(v)))))
