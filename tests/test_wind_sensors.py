"""Wind (sitl.wind) and sensor outputs (sitl.sensors) statistics, determinism, timing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pmrac_mav.config.sensors import ChannelConfig, SensorsConfig
from sitl.dynamics import G, make_state
from sitl.plant import Plant
from sitl.noise import normal4, philox4x32
from sitl.sensors import (
    CHANNELS, M_OMEGA, M_POS, M_Q, M_VEL, MEAS_SIZE, NOISE_SIZE, SensorModel, sense,
)
from sitl.wind import GUST_CAPACITY, WIND_PRM_SIZE, WindModel, wind_from_speed_dir, wind_step
from conftest import quat_mul



def quat_conj(q):
    return np.array([q[0], -q[1], -q[2], -q[3]])


# --- wind ---------------------------------------------------------------------------------
def test_wind_from_speed_and_direction_is_meteorological():
    assert tuple(wind_from_speed_dir(5.0, 270.0)) == (0.0, 5.0, 0.0)  # from west, blows east
    assert tuple(wind_from_speed_dir(5.0, 0.0)) == (-5.0, 0.0, 0.0)  # from north, blows south
    assert tuple(wind_from_speed_dir(2.0, 90.0)) == (0.0, -2.0, 0.0)
    np.testing.assert_allclose(wind_from_speed_dir(1.0, 225.0), [math.sqrt(0.5), math.sqrt(0.5), 0])
    with pytest.raises(ValueError):
        wind_from_speed_dir(-1.0, 0.0)


def test_gauss_markov_turbulence_statistics():
    sigma = np.array([2.0, 1.0, 0.5])
    tau, dt, n = 0.5, 0.05, 40000
    w = WindModel(np.random.default_rng(11), turbulence_m_s=sigma, tau_s=tau)
    out = np.empty((n, 3))
    for k in range(n):
        out[k] = w.step(k * dt, dt)
    out = out[200:]  # burn-in from the calm start
    np.testing.assert_allclose(out.std(axis=0), sigma, rtol=0.06)
    assert np.all(np.abs(out.mean(axis=0)) < 0.15 * sigma)
    lag1 = [np.corrcoef(out[:-1, i], out[1:, i])[0, 1] for i in range(3)]
    np.testing.assert_allclose(lag1, math.exp(-dt / tau), atol=0.01)


def test_gust_is_one_minus_cosine_with_peak_at_midpoint():
    w = WindModel(np.random.default_rng(0), mean_ned_m_s=(1.0, 0.0, 0.0))
    w.add_gust((0.0, 4.0, -1.0), start_s=1.0, duration_s=2.0)
    def at(t):
        return w.step(t, 0.01)
    np.testing.assert_allclose(at(0.5), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(at(1.0), [1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(at(1.5), [1.0, 2.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(at(2.0), [1.0, 4.0, -1.0], atol=1e-15)  # peak = amplitude
    np.testing.assert_allclose(at(2.5), [1.0, 2.0, -0.5], atol=1e-12)
    np.testing.assert_allclose(at(3.5), [1.0, 0.0, 0.0])
    for k in range(GUST_CAPACITY - 1):
        w.add_gust((1, 0, 0), 10.0 + k, 1.0)
    with pytest.raises(ValueError, match="gusts"):
        w.add_gust((1, 0, 0), 30.0, 1.0)
    w.add_gust((1, 0, 0), 30.0, 1.0, now_s=5.0)  # the first gust is over: its slot is reused
    assert w.n_gusts == GUST_CAPACITY
    with pytest.raises(ValueError, match="duration"):
        w.add_gust((1, 0, 0), 30.0, 0.0)


def test_plant_gust_pushes_vehicle(vehicle):
    p = Plant(vehicle, physics_rate_hz=250.0, initial_pos_ned=(0, 0, -10))
    h = vehicle.mass_kg * G / 4
    p.reset((0, 0, -10), motor_thrust_n=[h] * 4)
    p.add_gust((0.0, 2.0, 0.0), start_s=0.2, duration_s=0.4)
    p.step([h] * 4, 50)  # 0.2 s, before the gust
    assert abs(p.x[4]) < 1e-12
    p.step([h] * 4, 100)
    assert p.x[4] > 0.1  # pushed east


def test_wind_kernel_matches_python():
    rng = np.random.default_rng(5)
    w = WindModel(rng, mean_ned_m_s=(1, 2, 0), turbulence_m_s=(1, 1, 0.3), tau_s=(0.5, 1, 2))
    w.add_gust((0, 3, 0), 0.0, 1.0)
    assert w.prm.shape == (WIND_PRM_SIZE,)
    sa, sb = np.array([0.3, -0.2, 0.1]), np.array([0.3, -0.2, 0.1])
    oa, ob = np.zeros(3), np.zeros(3)
    for k in range(20):
        n3 = rng.standard_normal(3)
        wind_step(sa, w.prm, n3, 0.03 * k, 0.01, oa)
        wind_step.py_func(sb, w.prm, n3, 0.03 * k, 0.01, ob)
    np.testing.assert_allclose(oa, ob, atol=1e-12)
    np.testing.assert_allclose(sa, sb, atol=1e-12)


# --- sensors ---------------------------------------------------------------------------------
NOISY = SensorsConfig(
    position=ChannelConfig(noise=0.1, bias=(0.05, -0.02, 0.01), rate_hz=100.0),
    velocity=ChannelConfig(noise=0.2, bias=(0.0, 0.1, 0.0), rate_hz=100.0),
    attitude=ChannelConfig(noise=0.01, bias=(0.002, 0.0, -0.003), rate_hz=250.0),
    rates=ChannelConfig(noise=0.05, bias=(0.01, 0.02, -0.01), rate_hz=500.0),
)


def truth_state():
    q = np.array([0.8, 0.2, -0.3, 0.4])
    return make_state((1.0, -2.0, -10.0), (0.5, 0.2, -0.1), q / np.linalg.norm(q), (0.1, -0.2, 0.3))


def test_sensor_noise_and_bias_match_config():
    x = truth_state()
    sm = SensorModel(NOISY, np.random.default_rng(21))
    n = 20000
    meas = np.array([sm.measure_now(x) for _ in range(n)])
    q_true = x[M_Q:M_Q + 4]
    # attitude error as a body-frame rotation vector: q_true⁻¹ ⊗ q_meas ≈ (1, r/2)
    rv = np.array([2.0 * quat_mul(quat_conj(q_true), m[M_Q:M_Q + 4])[1:] for m in meas])
    np.testing.assert_allclose(np.linalg.norm(meas[:, M_Q:M_Q + 4], axis=1), 1.0, atol=1e-14)
    cases = [
        (meas[:, M_POS:M_POS + 3] - x[M_POS:M_POS + 3], NOISY.position),
        (meas[:, M_VEL:M_VEL + 3] - x[M_VEL:M_VEL + 3], NOISY.velocity),
        (rv, NOISY.attitude),
        (meas[:, M_OMEGA:M_OMEGA + 3] - x[M_OMEGA:M_OMEGA + 3], NOISY.rates),
    ]
    for err, ch in cases:
        np.testing.assert_allclose(err.std(axis=0), ch.noise, rtol=0.05)
        np.testing.assert_allclose(err.mean(axis=0), ch.bias, atol=5 * ch.noise / math.sqrt(n))


def test_sensors_same_seed_identical_and_different_seed_differs():
    x = truth_state()
    a = SensorModel(NOISY, np.random.default_rng(3))
    b = SensorModel(NOISY, np.random.default_rng(3))
    c = SensorModel(NOISY, np.random.default_rng(4))
    ma = np.array([a.measure_now(x) for _ in range(50)])
    mb = np.array([b.measure_now(x) for _ in range(50)])
    mc = np.array([c.measure_now(x) for _ in range(50)])
    np.testing.assert_array_equal(ma, mb)
    assert not np.array_equal(ma, mc)


def test_plant_same_seed_identical(vehicle):
    def run(seed):
        p = Plant(vehicle, physics_rate_hz=250.0, sensors=NOISY, seed=seed)
        p.set_wind((0, 2, 0), turbulence_m_s=1.0, tau_s=0.5)
        h = vehicle.mass_kg * G / 4
        p.reset((0, 0, -10), motor_thrust_n=[h] * 4)
        out = []
        for _ in range(20):
            p.step([h] * 4, 5)
            m = p.measure()
            out.append(np.concatenate([p.x, m.pos_ned_m, m.q_wxyz, m.omega_frd_rad_s]))
        return np.array(out)
    np.testing.assert_array_equal(run(9), run(9))
    assert not np.array_equal(run(9), run(10))


def test_disabled_sensors_are_exact(vehicle):
    x = truth_state()
    sm = SensorModel(SensorsConfig(position=NOISY.position, enabled=False), np.random.default_rng(0))
    np.testing.assert_array_equal(sm.measure_now(x), x[:MEAS_SIZE])
    p = Plant(vehicle, physics_rate_hz=250.0, sensors=SensorsConfig(enabled=False),
              initial_pos_ned=(0, 0, -10))
    p.set_wind((1, 0, 0), turbulence_m_s=0.5)
    p.step([2.0, 2.5, 2.4, 2.6], 37)
    m, t = p.measure(), p.truth()
    for name in ("pos_ned_m", "vel_ned_m_s", "q_wxyz", "omega_frd_rad_s", "accel_frd_m_s2"):
        np.testing.assert_array_equal(getattr(m, name), getattr(t, name))
    assert m.t_s == t.t_s == pytest.approx(37 / 250.0)


def test_rate_and_delay():
    """Position at 50 Hz with 20 ms delay: at t the output is the truth at floor((t - d)/P) P."""
    cfg = SensorsConfig(
        position=ChannelConfig(noise=0.0, rate_hz=50.0, delay_s=0.02),
        velocity=ChannelConfig(noise=0.0, rate_hz=100.0, delay_s=0.0),
        attitude=ChannelConfig(noise=0.0, rate_hz=250.0),
        rates=ChannelConfig(noise=0.0, rate_hz=500.0, delay_s=0.005),
    )
    dt = 1e-3
    sm = SensorModel(cfg, np.random.default_rng(0), dt_s=dt)
    assert sm.channel_period_s("position") == pytest.approx(0.02)
    assert sm.channel_delay_s("position") == pytest.approx(0.02)
    np.testing.assert_allclose(sm.period_s, [0.02, 0.01, 0.004, 0.002])
    np.testing.assert_allclose(sm.delay_s, [0.02, 0.0, 0.0, 0.005])
    assert CHANNELS == ("position", "velocity", "attitude", "rates")
    x = make_state()
    for k in range(201):
        t = k * dt
        x[0] = t  # position north = t: the output shows when it was sampled
        x[3] = t  # velocity north = t
        x[10] = t  # roll rate = t
        out = sm.sample(x, t, accel_frd=(t, 0.0, -G))
        if k == 0:
            assert out[0] == 0.0
        if t >= 0.02:
            assert out[0] == pytest.approx(math.floor((t - 0.02) / 0.02 + 1e-9) * 0.02, abs=1e-12)
        assert out[3] == pytest.approx(math.floor(t / 0.01 + 1e-9) * 0.01, abs=1e-12)
        if t >= 0.005:
            assert out[10] == pytest.approx(math.floor((t - 0.005) / 0.002 + 1e-9) * 0.002, abs=1e-12)
    _, acc = sm.latest(0.2)
    assert acc[0] == pytest.approx(0.194)  # accel travels with the rates channel


def test_plant_measure_honours_rates_and_default_noise(vehicle):
    p = Plant(vehicle, physics_rate_hz=1000.0, seed=2, initial_pos_ned=(0, 0, -10))
    h = vehicle.mass_kg * G / 4
    p.reset((0, 0, -10), motor_thrust_n=[h] * 4)
    p.step([h] * 4, 3)
    a = p.measure()
    p.step([h] * 4, 3)  # 6 ms: position (100 Hz) holds, rates (500 Hz) update
    b = p.measure()
    np.testing.assert_array_equal(a.pos_ned_m, b.pos_ned_m)
    assert not np.array_equal(a.omega_frd_rad_s, b.omega_frd_rad_s)
    d = SensorsConfig()
    assert np.linalg.norm(b.pos_ned_m - [0, 0, -10]) < 6 * d.position.noise
    assert abs(np.linalg.norm(b.q_wxyz) - 1.0) < 1e-14


def test_sense_kernel_matches_python():
    rng = np.random.default_rng(8)
    x = truth_state()
    noise, bias = rng.normal(0, 0.05, NOISE_SIZE), rng.normal(0, 0.01, NOISE_SIZE)
    oa, ob = np.zeros(MEAS_SIZE), np.zeros(MEAS_SIZE)
    sense(x, noise, bias, oa)
    sense.py_func(x, noise, bias, ob)
    np.testing.assert_allclose(oa, ob, atol=1e-12)


# --- counter-based noise (sitl.noise) ----------------------------------------------------------
# Random123's known-answer vectors for Philox4x32-10 (tests/kat_vectors): counter, key -> output
PHILOX_KAT = [
    ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
    ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
    ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0),
     (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
]


@pytest.mark.parametrize("ctr,key,expected", PHILOX_KAT)
def test_philox_known_answers_compiled_and_interpreted(ctr, key, expected):
    assert tuple(philox4x32(*ctr, *key)) == expected
    assert tuple(getattr(philox4x32, "py_func", philox4x32)(*ctr, *key)) == expected


def test_normal4_compiled_equals_interpreted():
    key = np.array([0x12345678, 0x9ABCDEF0], dtype=np.int64)
    for index in (-3, 0, 1, 2 ** 33 + 5):
        a = normal4(key, index, 2, 0)
        b = getattr(normal4, "py_func", normal4)(key, index, 2, 0)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)


ALL_1KHZ = SensorsConfig(
    position=ChannelConfig(noise=0.1, bias=(0.05, -0.02, 0.01), rate_hz=1000.0),
    velocity=ChannelConfig(noise=0.2, bias=(0.0, 0.1, 0.0), rate_hz=1000.0),
    attitude=ChannelConfig(noise=0.01, bias=(0.002, 0.0, -0.003), rate_hz=1000.0),
    rates=ChannelConfig(noise=0.05, bias=(0.01, 0.02, -0.01), rate_hz=1000.0, delay_s=0.003),
)


def _sampled_errors(sm, x, n, every=1):
    """Measurement minus truth of the rate-sampled outputs (the path the runner and the SITL use)."""
    q_true = x[M_Q:M_Q + 4]
    rows = []
    for k in range(n):
        sm.push(k * sm.dt_s, x)
        if k % every == 0:
            m, _ = sm.latest(k * sm.dt_s)
            rv = 2.0 * quat_mul(quat_conj(q_true), m[M_Q:M_Q + 4])[1:]
            rows.append(np.concatenate([m[M_POS:M_POS + 3] - x[M_POS:M_POS + 3],
                                        m[M_VEL:M_VEL + 3] - x[M_VEL:M_VEL + 3], rv,
                                        m[M_OMEGA:M_OMEGA + 3] - x[M_OMEGA:M_OMEGA + 3]]))
    return np.array(rows)


def test_sampled_noise_statistics_std_bias_white_gaussian():
    """The rate-sampled outputs: std and bias as configured, the bias constant (no walk), the noise
    white (no correlation between successive samples, axes or channels) and Gaussian (tails, kurtosis)."""
    x = truth_state()
    n = 40000
    err = _sampled_errors(SensorModel(ALL_1KHZ, np.random.default_rng(5), dt_s=1e-3), x, n)[10:]
    sig = np.repeat([c.noise for c in (ALL_1KHZ.position, ALL_1KHZ.velocity, ALL_1KHZ.attitude,
                                       ALL_1KHZ.rates)], 3)
    bias = np.concatenate([ALL_1KHZ.position.bias, ALL_1KHZ.velocity.bias, ALL_1KHZ.attitude.bias,
                           ALL_1KHZ.rates.bias])
    m = len(err)
    np.testing.assert_allclose(err.std(axis=0), sig, rtol=0.03)
    assert np.all(np.abs(err.mean(axis=0) - bias) < 5 * sig / math.sqrt(m))
    half = m // 2   # the bias does not walk: both halves have the same mean
    assert np.all(np.abs(err[:half].mean(axis=0) - err[half:].mean(axis=0)) < 7 * sig / math.sqrt(half))
    z = (err - err.mean(axis=0)) / err.std(axis=0)
    lag1 = (z[1:] * z[:-1]).mean(axis=0)
    assert np.all(np.abs(lag1) < 5 / math.sqrt(m)), lag1
    corr = np.corrcoef(z.T)
    off = corr[~np.eye(12, dtype=bool)]
    assert np.all(np.abs(off) < 5 / math.sqrt(m)), off.max()
    frac2, frac3 = (np.abs(z) > 2).mean(), (np.abs(z) > 3).mean()
    assert 0.0455 * 0.93 < frac2 < 0.0455 * 1.07 and 0.0027 * 0.75 < frac3 < 0.0027 * 1.25
    kurt = (z ** 4).mean(axis=0)
    np.testing.assert_allclose(kurt, 3.0, atol=0.12)


def test_sampled_noise_depends_on_sample_index_not_on_polling():
    """Read every step or every 7th step: the samples both see are identical (the noise of sample k of a
    channel is a function of (seed, channel, k)), so a SITL and the in-process runner agree."""
    x = truth_state()
    a = _sampled_errors(SensorModel(ALL_1KHZ, np.random.default_rng(8), dt_s=1e-3), x, 700)
    b = _sampled_errors(SensorModel(ALL_1KHZ, np.random.default_rng(8), dt_s=1e-3), x, 700, every=7)
    np.testing.assert_array_equal(a[::7][5:], b[5:])
    c = _sampled_errors(SensorModel(ALL_1KHZ, np.random.default_rng(9), dt_s=1e-3), x, 700, every=7)
    assert not np.array_equal(b[5:], c[5:])
    sm = SensorModel(ALL_1KHZ, np.random.default_rng(8), dt_s=1e-3)
    np.testing.assert_array_equal(sm.sample_noise("position", 350), sm.sample_noise("position", 350))
    np.testing.assert_allclose(a[350, 0:3] - ALL_1KHZ.position.bias, sm.sample_noise("position", 350),
                               rtol=0, atol=1e-12)
