"""uXRCE-DDS link to PX4 (optional extra ``[dds]``: cyclonedds).

Importing this package does not import cyclonedds; :class:`DdsAutopilot`
raises :class:`DdsUnavailable` (one line, with the install hint) when it is
missing. Modules: :mod:`.px4_msgs` (generated types), :mod:`.gen_px4_msgs`
(the generator), :mod:`.participant` (topics, QoS, network configuration),
:mod:`.link` (the companion's :class:`~pmrac_mav.link.autopilot.AutopilotLink`),
:mod:`.bench` (latency and lockstep figures).
"""

from .participant import DdsError, DdsUnavailable, network_config, require, topic_name


def __getattr__(name):
    if name in ("DdsAutopilot", "motor_map", "diagnose_topics"):
        from . import link
        return getattr(link, name)
    raise AttributeError(name)


__all__ = ["DdsAutopilot", "DdsError", "DdsUnavailable", "motor_map", "network_config", "require", "topic_name"]
