"""The wire of ROS 2's Zenoh middleware (rmw_zenoh, Jazzy and later) in pure Python, no ROS install.

What a ROS 2 node on rmw_zenoh puts on Zenoh, after ros2/rmw_zenoh ``docs/design.md``:

* **Data keys** ``<domain>/<topic>/<pkg>::msg::dds_::<Name>_/<RIHS01 hash>``, the topic fully
  qualified and without its leading slash, e.g.
  ``0/tb1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45bf16...``. Publisher and
  subscriber meet by key, so a wrong type hash is a silent mismatch: the hashes come from
  :func:`convoy.protocol.ros2_types.rihs01` (REP 2011, over rosbags' bundled Jazzy store), which
  a unit test pins to ROS 2's golden values.
* **Payload**: CDR with the little-endian encapsulation header ``00 01 00 00``
  (:func:`~convoy.protocol.ros2_types.cdr_encode`).
* **Attachment** on every put, 33 bytes: int64 LE sequence number (from 1), int64 LE source
  timestamp (ns since the epoch), the byte ``0x10`` (the GID's length), the 16-byte GID of the
  publisher. rmw_zenoh drops a sample without it.
* **Liveliness tokens** feed the ROS graph (``ros2 node list``, ``ros2 topic list``)::

      @ros2_lv/<domain>/<zid>/<nid>/<id>/NN/<enclave>/<namespace>/<node>
      @ros2_lv/<domain>/<zid>/<nid>/<id>/MP|MS/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>

  names mangled (``/`` becomes ``%``, so the root namespace is ``%``), ``<zid>`` the session's
  Zenoh id, ``<nid>``/``<id>`` counters of the node and of every entity in the session, and
  ``<qos>`` the profile as rmw_zenoh writes it, empty fields meaning ROS 2's default profile
  (reliable, volatile, keep last 10). rmw_zenoh derives a GID from the token by XXH3-128; here it
  is BLAKE2b-128 of the token, as unique and as stable (the GID is opaque to every peer).

The ``dds`` style is zenoh-bridge-ros2dds's instead, for a robot on a DDS middleware behind that
bridge: the key is the topic without its leading slash under an optional prefix, raw CDR, no
attachment and no tokens.

Nothing here imports zenoh: a :class:`RawTransport` (``convoy.protocol.zenoh_bus.ZenohBus``, or
an in-memory stand-in) moves the bytes. :class:`RosNode` declares a node's tokens, publishers and
subscriptions on it. Callbacks only decode and hand over (bounded deque, then the transport's
wake-up); a payload that is not the declared type is counted and dropped.
"""

from __future__ import annotations

import collections
import re
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, Literal, Protocol

from convoy.protocol import ros2_types
from convoy.protocol.errors import ConfigError

__all__ = [
    "ADMIN_SPACE",
    "ATTACHMENT_LEN",
    "DEFAULT_QOS",
    "GID_LEN",
    "SENSOR_QOS",
    "Attachment",
    "RawPublisher",
    "RawToken",
    "RawTransport",
    "RosNode",
    "RosPublisher",
    "RosReceived",
    "RosSubscription",
    "Style",
    "bridge_key",
    "dds_type_name",
    "endpoint_token",
    "gid_of",
    "mangle",
    "node_token",
    "qualify",
    "topic_key",
    "validate_domain",
    "validate_namespace",
]

ADMIN_SPACE: Final = "@ros2_lv"
GID_LEN: Final = 16
ATTACHMENT_LEN: Final = 8 + 8 + 1 + GID_LEN
#: rmw_zenoh's QoS chunk for ROS 2's default profile: every field at its default is left empty.
DEFAULT_QOS: Final = "::,:,:,:,,"
#: Best effort, keep last 5: ROS 2's sensor-data profile, as rmw_zenoh writes it.
SENSOR_QOS: Final = "2::,5:,:,:,,"
MAX_DOMAIN: Final = 232
_ATTACHMENT = struct.Struct("<qqB16s")
_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_TYPE = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)/msg/([A-Za-z][A-Za-z0-9_]*)\Z")

Style = Literal["rmw", "dds"]


# --- names and keys ------------------------------------------------------------------------------


def validate_domain(domain: int) -> int:
    """A ROS domain id (``ROS_DOMAIN_ID``): an int in 0..232."""
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= MAX_DOMAIN:
        raise ConfigError(f"ROS domain id must be an int in 0..{MAX_DOMAIN}, got {domain!r}")
    return domain


def _check_node_name(name: str) -> None:
    if not isinstance(name, str) or not _TOKEN.match(name):
        raise ConfigError(f"node name {name!r}: one ROS name token (letters, digits and _)")


def _check_tokens(name: str, what: str) -> None:
    for token in name.strip("/").split("/"):
        if not _TOKEN.match(token):
            raise ConfigError(
                f"{what} {name!r}: {token!r} is not a ROS name token "
                "(letters, digits and _, not starting with a digit; no empty token)"
            )


def validate_namespace(namespace: str) -> str:
    """A node namespace made absolute: ``tb1`` and ``/tb1/`` become ``/tb1``; ``""`` is ``/``."""
    if not isinstance(namespace, str):
        raise ConfigError(f"namespace must be a string, got {namespace!r}")
    ns = "/" + namespace.strip("/")
    if ns != "/":
        _check_tokens(ns, "namespace")
    return ns


def qualify(namespace: str, topic: str) -> str:
    """The fully qualified name of ``topic`` seen from ``namespace`` (ROS name resolution): a
    relative name goes under the namespace, an absolute one (``/x``) stays as it is."""
    if not isinstance(topic, str) or not topic.strip("/"):
        raise ConfigError(f"topic name must be a non-empty string, got {topic!r}")
    if topic.startswith("~"):
        raise ConfigError(f"topic {topic!r}: private names (~) are not supported")
    if topic.endswith("/"):
        raise ConfigError(f"topic {topic!r}: a name does not end with /")
    _check_tokens(topic, "topic")
    if topic.startswith("/"):
        return topic
    ns = validate_namespace(namespace)
    return f"{ns.rstrip('/')}/{topic}"


def dds_type_name(type_name: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_``: a key's type chunk."""
    m = _TYPE.match(type_name)
    if m is None:
        raise ConfigError(f"message type {type_name!r}: expected <pkg>/msg/<Name>")
    return f"{m.group(1)}::msg::dds_::{m.group(2)}_"


def topic_key(domain: int, fq_topic: str, type_name: str) -> str:
    """rmw_zenoh's data key of a fully qualified topic of ``type_name``."""
    qualify("/", fq_topic)
    name = fq_topic.strip("/")
    dds, rihs = dds_type_name(type_name), ros2_types.rihs01(type_name)
    return f"{validate_domain(domain)}/{name}/{dds}/{rihs}"


def bridge_key(fq_topic: str, prefix: str = "") -> str:
    """zenoh-bridge-ros2dds's key of a topic: its name without the leading slash, under the
    bridge's optional ``namespace`` prefix."""
    qualify("/", fq_topic)
    name = fq_topic.strip("/")
    pre = prefix.strip("/")
    if pre:
        _check_tokens(pre, "bridge prefix")
        return f"{pre}/{name}"
    return name


def mangle(name: str) -> str:
    """A ROS name as one key chunk of a liveliness token (``/`` becomes ``%``)."""
    return name.replace("/", "%")


def node_token(domain: int, zid: str, nid: int, namespace: str, node: str) -> str:
    """The ``NN`` token of a node (its entity id is its node id), in the default enclave ``/``."""
    _check_node_name(node)
    ns = validate_namespace(namespace)
    return f"{ADMIN_SPACE}/{validate_domain(domain)}/{zid}/{nid}/{nid}/NN/%/{mangle(ns)}/{node}"


def endpoint_token(
    kind: Literal["MP", "MS"],
    domain: int,
    zid: str,
    nid: int,
    eid: int,
    namespace: str,
    node: str,
    fq_topic: str,
    type_name: str,
    qos: str = DEFAULT_QOS,
) -> str:
    """The ``MP`` (publisher) or ``MS`` (subscription) token of an endpoint of node ``node``."""
    if kind not in ("MP", "MS"):
        raise ConfigError(f"endpoint kind must be MP or MS, got {kind!r}")
    _check_node_name(node)
    qualify("/", fq_topic)
    ns = validate_namespace(namespace)
    return (
        f"{ADMIN_SPACE}/{validate_domain(domain)}/{zid}/{nid}/{eid}/{kind}/%/{mangle(ns)}/{node}/"
        f"{mangle(fq_topic)}/{dds_type_name(type_name)}/{ros2_types.rihs01(type_name)}/{qos}"
    )


def gid_of(token: str) -> bytes:
    """The 16-byte GID of an entity, derived from its liveliness token."""
    import hashlib  # here: hashlib loads OpenSSL, which no agent that never speaks ROS should carry

    return hashlib.blake2b(token.encode(), digest_size=GID_LEN).digest()


# --- the attachment ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Attachment:
    """The 33 bytes rmw_zenoh puts beside every sample's payload."""

    seq: int
    stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != GID_LEN:
            raise ValueError(f"a GID is {GID_LEN} bytes, got {len(self.gid)}")
        return _ATTACHMENT.pack(self.seq, self.stamp_ns, GID_LEN, self.gid)

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        """Raises ValueError naming what is wrong (length, GID length byte)."""
        if len(data) != ATTACHMENT_LEN:
            raise ValueError(f"attachment is {len(data)} bytes, rmw_zenoh's is {ATTACHMENT_LEN}")
        seq, stamp_ns, n, gid = _ATTACHMENT.unpack(data)
        if n != GID_LEN:
            raise ValueError(f"attachment GID length byte is {n:#x}, expected {GID_LEN:#x}")
        return cls(seq, stamp_ns, gid)


# --- the transport seam --------------------------------------------------------------------------


class RawToken(Protocol):
    def close(self) -> None: ...


class RawPublisher(Protocol):
    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        """Send ``payload`` (and ``attachment``); raises BusError when the transport fails."""
        ...


class RawTransport(Protocol):
    """Byte-level Zenoh access for another system's protocol (``ZenohBus`` provides it).

    ``raw_subscribe``'s callback runs on a transport thread with the key, the payload and the
    attachment (None when the sample has none); it must only hand data over, and the transport
    sets :attr:`wakeup` after it returns.
    """

    wakeup: threading.Event

    def zid(self) -> str:
        """This session's Zenoh id as Zenoh prints it."""
        ...

    def raw_publisher(self, key: str, *, reliable: bool = True) -> RawPublisher: ...

    def raw_subscribe(
        self, key_expr: str, on_sample: Callable[[str, bytes, bytes | None], None]
    ) -> RawToken: ...

    def declare_token(self, key: str) -> RawToken: ...


# --- a node ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RosReceived:
    """One decoded ROS message, its key, its attachment (None in the ``dds`` style) and the
    receiver's wall clock (``time.time_ns()``) at hand-over."""

    key: str
    message: Any
    attachment: Attachment | None
    recv_ns: int


class RosSubscription:
    """Decoded messages of one topic, a bounded FIFO the owner's loop drains; rejects by reason
    (``ros_cdr``: not a CDR message of the type; ``ros_attachment``: a malformed attachment, the
    message still used; ``ros_overflow``: the oldest dropped for a reader that fell behind)."""

    def __init__(self, type_name: str, key: str, token: str | None, maxlen: int = 64) -> None:
        self.type_name = type_name
        self.key = key
        self.token = token
        self.rejected: Counter[str] = Counter()
        self._queue: collections.deque[RosReceived] = collections.deque()
        self._maxlen = maxlen
        self._lock = threading.Lock()
        self.handle: RawToken | None = None

    def on_sample(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        recv_ns = time.time_ns()
        try:
            msg = ros2_types.cdr_decode(payload, self.type_name)
        except ValueError:
            with self._lock:
                self.rejected["ros_cdr"] += 1
            return
        att = None
        if attachment is not None:
            try:
                att = Attachment.decode(attachment)
            except ValueError:
                with self._lock:
                    self.rejected["ros_attachment"] += 1
        with self._lock:
            if len(self._queue) >= self._maxlen:
                self._queue.popleft()
                self.rejected["ros_overflow"] += 1
            self._queue.append(RosReceived(key, msg, att, recv_ns))

    def drain(self) -> list[RosReceived]:
        with self._lock:
            out = list(self._queue)
            self._queue.clear()
            return out

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self.rejected)


class RosPublisher:
    """A publisher of one topic: CDR payload, and in the ``rmw`` style the 33-byte attachment
    with a sequence number from 1 and this publisher's GID."""

    def __init__(
        self, raw: RawPublisher, type_name: str, key: str, token: str | None, gid: bytes
    ) -> None:
        self._raw = raw
        self.type_name = type_name
        self.key = key
        self.token = token
        self.gid = gid
        self.seq = 0

    def publish(self, msg: Any, stamp_ns: int | None = None) -> bytes:
        """Encode and send ``msg``; return the payload sent."""
        payload = ros2_types.cdr_encode(msg, self.type_name)
        self.publish_payload(payload, stamp_ns)
        return payload

    def publish_payload(self, payload: bytes, stamp_ns: int | None = None) -> None:
        self.seq += 1
        att = None
        if self.token is not None:
            now = time.time_ns() if stamp_ns is None else stamp_ns
            att = Attachment(self.seq, now, self.gid).encode()
        self._raw.put(payload, att)


class RosNode:
    """One ROS 2 node on a :class:`RawTransport`: its ``NN`` token, and an ``MP``/``MS`` token
    for each publisher and subscription (``rmw`` style; the ``dds`` style declares none).

    Args:
        transport: the Zenoh session (the same one as convoy's keys, or a second one).
        name: the node's name (a ROS name token).
        namespace: the node's namespace; relative topic names resolve under it.
        domain: the ROS domain id (``ROS_DOMAIN_ID``), the first chunk of every ``rmw`` key.
        style: ``rmw`` (rmw_zenoh) or ``dds`` (zenoh-bridge-ros2dds).
        bridge_prefix: the bridge's key prefix (``dds`` style only).
    """

    def __init__(
        self,
        transport: RawTransport,
        name: str,
        namespace: str = "/",
        *,
        domain: int = 0,
        style: Style = "rmw",
        bridge_prefix: str = "",
    ) -> None:
        if style not in ("rmw", "dds"):
            raise ConfigError(f"ROS key style must be rmw or dds, got {style!r}")
        _check_node_name(name)
        self.transport = transport
        self.name = name
        self.namespace = validate_namespace(namespace)
        self.domain = validate_domain(domain)
        self.style: Style = style
        self.bridge_prefix = bridge_prefix
        if bridge_prefix:
            _check_tokens(bridge_prefix.strip("/"), "bridge prefix")
        self.zid = transport.zid() if style == "rmw" else ""
        self.nid = 0
        self._next_eid = 1
        self.tokens: list[str] = []
        self._handles: list[RawToken] = []
        self.subscriptions: list[RosSubscription] = []
        if style == "rmw":
            token = node_token(self.domain, self.zid, self.nid, self.namespace, name)
            self._handles.append(transport.declare_token(token))
            self.tokens.append(token)

    def key(self, topic: str, type_name: str) -> str:
        fq = qualify(self.namespace, topic)
        if self.style == "dds":
            return bridge_key(fq, self.bridge_prefix)
        return topic_key(self.domain, fq, type_name)

    def _endpoint(self, kind: Literal["MP", "MS"], topic: str, type_name: str, qos: str) -> str:
        eid, self._next_eid = self._next_eid, self._next_eid + 1
        fq = qualify(self.namespace, topic)
        token = endpoint_token(
            kind,
            self.domain,
            self.zid,
            self.nid,
            eid,
            self.namespace,
            self.name,
            fq,
            type_name,
            qos,
        )
        self._handles.append(self.transport.declare_token(token))
        self.tokens.append(token)
        return token

    def publisher(self, topic: str, type_name: str, *, qos: str = DEFAULT_QOS) -> RosPublisher:
        key = self.key(topic, type_name)
        raw = self.transport.raw_publisher(key, reliable=not qos.startswith("2:"))
        token = self._endpoint("MP", topic, type_name, qos) if self.style == "rmw" else None
        gid = gid_of(token or key)
        return RosPublisher(raw, type_name, key, token, gid)

    def subscribe(
        self, topic: str, type_name: str, *, qos: str = DEFAULT_QOS, maxlen: int = 64
    ) -> RosSubscription:
        key = self.key(topic, type_name)
        ros2_types.rihs01(type_name)  # an unknown type fails here, before anything is declared
        sub = RosSubscription(type_name, key, None, maxlen)
        sub.handle = self.transport.raw_subscribe(key, sub.on_sample)
        self._handles.append(sub.handle)
        if self.style == "rmw":
            sub.token = self._endpoint("MS", topic, type_name, qos)
        self.subscriptions.append(sub)
        return sub

    def rejected(self) -> Counter[str]:
        out: Counter[str] = Counter()
        for sub in self.subscriptions:
            out.update(sub.counts())
        return out

    def close(self) -> None:
        """Undeclare every token and subscription (the ROS graph sees the node leave)."""
        handles, self._handles = self._handles, []
        for h in reversed(handles):
            h.close()
