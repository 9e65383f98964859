"""Sensor output model settings (DESIGN §3): what an EKF would hand the controller."""

from __future__ import annotations

from dataclasses import dataclass

from .schema import param


@dataclass(frozen=True, kw_only=True)
class ChannelConfig:
    """One sensor channel: white noise (1-sigma), constant bias, output rate, delay."""

    noise: float = param(0.0, lo=0.0, hi=10.0, doc="white-noise standard deviation (channel unit)")
    bias: tuple[float, ...] = param((0.0, 0.0, 0.0), lo=-10.0, hi=10.0, shape=3, doc="constant bias per axis")
    rate_hz: float = param(250.0, unit="Hz", lo=1.0, hi=10000.0, doc="output rate")
    delay_s: float = param(0.0, unit="s", lo=0.0, hi=0.5, doc="transport delay")


def _ch(noise, rate_hz):
    return lambda: ChannelConfig(noise=noise, rate_hz=rate_hz)


@dataclass(frozen=True, kw_only=True)
class SensorsConfig:
    """Defaults are the 'default sensor noise' of the project: a good EKF on a small quad.

    attitude: rad (small-angle rotation noise), rates: rad/s, position: m, velocity: m/s.
    """

    attitude: ChannelConfig = param(default_factory=_ch(0.002, 500.0), doc="attitude (rad)")
    rates: ChannelConfig = param(default_factory=_ch(0.005, 500.0), doc="body rates (rad/s)")
    position: ChannelConfig = param(default_factory=_ch(0.005, 100.0), doc="position NED (m)")
    velocity: ChannelConfig = param(default_factory=_ch(0.01, 100.0), doc="velocity NED (m/s)")
    enabled: bool = param(True, doc="false: perfect measurements (noise and bias off)")
