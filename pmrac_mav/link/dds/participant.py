"""A cyclonedds participant speaking PX4's uXRCE-DDS topics.

PX4's ``uxrce_dds_client`` (through the Micro XRCE-DDS agent) publishes
``rt/<ns>/fmu/out/<topic>[_v<N>]`` and subscribes ``rt/<ns>/fmu/in/<topic>``
with the types of :mod:`.px4_msgs`; best-effort, volatile QoS on both sides.
This module knows those names, the QoS, and how to configure cyclonedds for
one network interface (loopback by default: no multicast, unicast discovery
to 127.0.0.1 only, so tests never leave the machine).

Raises :class:`DdsUnavailable` (one-line message) when cyclonedds is not
installed; nothing here imports it at module import time except through
:func:`require`.
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass
from typing import Callable


_DOMAINS: dict = {}
_DOMAINS_LOCK = threading.Lock()


class DdsUnavailable(RuntimeError):
    """The optional DDS extra is not installed (``pip install 'pmrac-mav[dds]'``)."""


class DdsError(RuntimeError):
    """A DDS link problem with a one-line explanation (agent unreachable, wrong message version, ...)."""


def require():
    """Import cyclonedds or raise :class:`DdsUnavailable` with the install hint."""
    try:
        import cyclonedds.domain  # noqa: F401
        import cyclonedds.idl  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise DdsUnavailable(f"DDS output needs cyclonedds: pip install 'pmrac-mav[dds]' ({e})") from None
    except OSError as e:  # pragma: no cover - broken libddsc
        raise DdsUnavailable(f"cyclonedds is installed but its C library does not load: {e}") from None
    from . import px4_msgs
    return px4_msgs


def network_config(interface: str = "127.0.0.1", peers: tuple[str, ...] | None = None,
                   max_participants: int = 32) -> str:
    """cyclonedds XML for one interface; loopback: multicast off, peers 127.0.0.1.

    ``interface`` is an address or interface name (``eth0``); for anything but
    loopback multicast discovery stays on unless ``peers`` are given.
    """
    loop = interface in ("127.0.0.1", "lo", "localhost")
    if loop:
        peers = ("127.0.0.1",) if peers is None else peers
    iface = (f'<NetworkInterface address="{interface}"/>' if interface[:1].isdigit()
             else f'<NetworkInterface name="{interface}"/>')
    peer_xml = "".join(f'<Peer address="{p}"/>' for p in (peers or ()))
    multicast = "false" if (loop or peers) else "default"
    return ("<CycloneDDS><Domain id=\"any\"><General><Interfaces>" + iface + "</Interfaces>"
            f"<AllowMulticast>{multicast}</AllowMulticast></General>"
            "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
            f"<MaxAutoParticipantIndex>{int(max_participants)}</MaxAutoParticipantIndex>"
            + (f"<Peers>{peer_xml}</Peers>" if peer_xml else "") +
            "</Discovery></Domain></CycloneDDS>")


def topic_name(base: str, msg_cls, namespace: str = "") -> str:
    """DDS topic name PX4 uses: ``fmu/out/vehicle_status`` + VehicleStatus v2 → ``rt/fmu/out/vehicle_status_v2``."""
    base = base.lstrip("/")
    ns = namespace.strip("/")
    name = f"rt/{ns}/{base}" if ns else f"rt/{base}"
    v = int(getattr(msg_cls, "MESSAGE_VERSION", 0))
    return f"{name}_v{v}" if v else name


def split_version(topic: str) -> tuple[str, int]:
    """``rt/fmu/out/vehicle_status_v2`` → (``rt/fmu/out/vehicle_status``, 2); no suffix → version 0."""
    head, sep, tail = topic.rpartition("_v")
    if sep and tail.isdigit():
        return head, int(tail)
    return topic, 0


@dataclass
class Endpoint:
    base: str           # e.g. "fmu/out/vehicle_odometry"
    msg: str            # message class name in px4_msgs


class Participant:
    """One DDS participant in a domain, with PX4-style readers and writers.

    ``reader(base, msg_name, callback)`` calls ``callback(sample)`` from
    cyclonedds' listener thread for every sample; ``writer(base, msg_name)``
    returns a function that publishes one sample. ``remote_topics()`` lists
    the topic names other participants publish or subscribe (from DDS
    discovery), used to detect a PX4 with other message versions.
    """

    def __init__(self, domain_id: int = 0, *, interface: str | None = "127.0.0.1",
                 peers: tuple[str, ...] | None = None, namespace: str = "", depth: int = 16):
        self.msgs = require()
        from cyclonedds.core import Qos, Policy
        from cyclonedds.domain import Domain, DomainParticipant
        if not 0 <= int(domain_id) <= 232:
            raise DdsError(f"DDS domain id {domain_id} out of range 0..232")
        self.domain_id = int(domain_id)
        self.namespace = namespace
        config = None
        if os.environ.get("CYCLONEDDS_URI") is None and interface is not None:
            config = network_config(interface, peers)
        try:
            with _DOMAINS_LOCK:  # cyclonedds configures a domain once per process
                if config and self.domain_id not in _DOMAINS:
                    _DOMAINS[self.domain_id] = (Domain(self.domain_id, config), config)
                elif config and _DOMAINS.get(self.domain_id, (None, config))[1] != config:
                    raise DdsError(f"DDS domain {domain_id} is already configured differently in this process")
            self.dp = DomainParticipant(self.domain_id)
        except DdsError:
            raise
        except Exception as e:  # cyclonedds raises DDSException with a return code
            raise DdsError(f"cannot create a DDS participant in domain {domain_id}: {e}") from None
        self.qos = Qos(Policy.Reliability.BestEffort, Policy.Durability.Volatile,
                       Policy.History.KeepLast(depth))
        self._topics = {}
        self._entities = []
        self._lock = threading.Lock()
        self.closed = False
        self.invalid_samples = 0   # dispose / unregister notifications taken and dropped (no data)

    def topic(self, base: str, msg_name: str):
        from cyclonedds.topic import Topic
        cls = self.msgs.MESSAGES[msg_name]
        name = topic_name(base, cls, self.namespace)
        t = self._topics.get(name)
        if t is None:
            t = self._topics[name] = Topic(self.dp, name, cls)
        return t

    def writer(self, base: str, msg_name: str) -> Callable:
        from cyclonedds.pub import DataWriter
        w = DataWriter(self.dp, self.topic(base, msg_name), qos=self.qos)
        self._entities.append(w)
        return w.write

    def reader(self, base: str, msg_name: str, callback: Callable) -> object:
        from cyclonedds.core import Listener
        from cyclonedds.internal import InvalidSample
        from cyclonedds.sub import DataReader

        def on_data_available(reader):
            try:
                for s in reader.take(N=64):
                    # a dispose / unregister notification (a writer went away): no data fields
                    if isinstance(s, InvalidSample):
                        self.invalid_samples += 1
                        continue
                    callback(s)
            except Exception:  # noqa: BLE001 - a listener thread must never die; callback counts its own errors
                if not self.closed:
                    raise

        r = DataReader(self.dp, self.topic(base, msg_name), qos=self.qos,
                       listener=Listener(on_data_available=on_data_available))
        self._entities.append(r)
        return r

    def matched(self, entity) -> int:
        """Number of matched remote endpoints of a reader or writer made here."""
        try:
            if hasattr(entity, "get_subscription_matched_status"):
                return entity.get_subscription_matched_status().current_count
            return entity.get_publication_matched_status().current_count
        except Exception:  # noqa: BLE001
            return 0

    def remote_topics(self) -> set[str]:
        """Topic names of every remote writer and reader discovered so far."""
        from cyclonedds.builtin import BuiltinTopicDcpsPublication, BuiltinTopicDcpsSubscription
        from cyclonedds.builtin import BuiltinDataReader
        names = set()
        for bt in (BuiltinTopicDcpsPublication, BuiltinTopicDcpsSubscription):
            try:
                r = BuiltinDataReader(self.dp, bt)
                for s in r.read(N=4096):
                    if s.participant_key != self.dp.guid:
                        names.add(s.topic_name)
            except Exception:  # noqa: BLE001 - discovery data is advisory
                continue
        return names

    def close(self) -> None:
        self.closed = True
        for e in self._entities:
            try:
                e.set_listener(None)
            except Exception:  # noqa: BLE001
                pass
        self._entities.clear()
        self._topics.clear()
        self.dp = None
