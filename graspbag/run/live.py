"""``graspbag run --live``: what a run writes, served as it is written over the Foxglove WebSocket protocol
(Foxglove's own SDK, ``foxglove-sdk``), so Foxglove or Lichtblick can watch a long run from its start.

Every channel the output MCAP registers is advertised with the same topic, message encoding and schema,
and every message written to it is published with its log time (the viewer's timeline plays the run).
The MCAP output is unchanged; metadata and attachments stay in the file only.

Drop policy (a slow or stalled client never slows the run or grows its memory): the SDK keeps a queue of
at most :data:`BACKLOG` outgoing messages per client and drops the oldest data message when it is full
(a client whose control queue fills is disconnected); publishing never waits for a client.

A viewer subscribes to a channel only after it is advertised, so the first messages of a new channel
would reach nobody: when a client is connected, a new channel is held up to :data:`SETTLE_S` for the
clients to subscribe (once per channel; never when no one watches; advertised again after it, since the
SDK can refuse a subscription that comes at once: :meth:`LiveView._advertised`), then up to
:data:`TOPIC_SETTLE_S` more for the clients that surely want it: those subscribed to another
channel of its topic (a later recording of a fleet, in another encoding), those subscribed to every
channel so far, and for the first channel every client known. A viewer under load can take longer than
:data:`SETTLE_S` to ask; a client that leaves is unsubscribed by the SDK, so it holds nothing up, and
one that does not want a channel costs it the short wait only.

Clients are counted when they connect: the SDK tells a server nothing of a connection until the client
asks for something, so the server's established TCP connections are read from the kernel's table
(``/proc/net/tcp``, ``tcp6``; Linux); elsewhere a client counts once it asks for the parameters
(Foxglove and Lichtblick do on connecting) or subscribes. A client counts as having *watched* the run
once a message was published on a channel it was subscribed to (one that connects and leaves before the
first message did not).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from graspbag.errors import ConfigError

BACKLOG = 64  #: outgoing messages queued per client before the oldest is dropped
SETTLE_S = 0.5  #: how long a new channel waits for connected clients to subscribe
TOPIC_SETTLE_S = 5.0  #: how long a new channel waits for the clients that surely want it
POLL_S = 0.05  #: how often a wait looks at the connections
#: how long a connection the SDK does not know yet may take to become a client before reading starts
HANDSHAKE_S = 2.0
INSTALL = "pip install 'graspbag[live]' (foxglove-sdk)"
_TCP_TABLES = (Path("/proc/net/tcp"), Path("/proc/net/tcp6"))
_ESTABLISHED = "01"  #: the state column of the kernel's table


def established(port: int, tables: tuple[Path, ...] = _TCP_TABLES) -> int | None:
    """The TCP connections in the ESTABLISHED state whose local port is ``port`` (a server's accepted
    connections), from the kernel's tables; None where there are none to read (not Linux)."""
    total, read = 0, False
    for table in tables:
        try:
            lines = table.read_text(encoding="ascii", errors="replace").splitlines()[1:]
        except OSError:
            continue
        read = True
        for line in lines:
            fields = line.split()
            if (
                len(fields) > 3
                and fields[3] == _ESTABLISHED
                and fields[1].rpartition(":")[2] == f"{port:04X}"
            ):
                total += 1
    return total if read else None


def parse_address(value: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (``[::1]:PORT`` for IPv6) → (host, port); the host defaults to 127.0.0.1."""
    text = value.strip()
    host, _, port_text = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    host = host or "127.0.0.1"
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(
            f"--live {value!r}: expected [HOST:]PORT with a port 0..65535 (0: any free port), e.g. 8765 or "
            "0.0.0.0:8765"
        )
    return host, int(port_text)


class LiveView:
    """A Foxglove WebSocket server mirroring a run's output; one per command, over every recording
    of a local fleet. Thread-safe: the writer's threads publish."""

    def __init__(
        self, host: str, port: int, name: str = "graspbag", backlog: int = BACKLOG, wait_s: float = 0.0
    ) -> None:
        try:
            import foxglove
        except ImportError as err:
            raise ConfigError(f"--live needs Foxglove's SDK: {INSTALL}") from err
        self._fg = foxglove
        self._lock = threading.Condition()
        self._clients: set[int] = set()  #: clients that asked for something (the SDK's ids)
        self._watched: set[int] = set()  #: clients subscribed to a channel when a message went out
        self._peak = 0  #: the most connections seen at once
        self._subscribed: dict[int, set[int]] = {}  #: channel id → clients subscribed to it
        self._channels: dict[tuple[str, str, str, str, bytes], Any] = {}
        self._params: dict[str, str] = {"graspbag.state": "starting"}
        self.published = 0
        self.wait_s = wait_s  #: ``--live-wait``: how long the first recording waits for a first client
        self._waited = False
        self.waited_s: float | None = None  #: how long the first recording waited for a client
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=name,
                host=host,
                port=port,
                context=self.context,
                capabilities=[foxglove.Capability.Parameters],
                server_listener=_listener(self),
                message_backlog_size=backlog,
            )
        except RuntimeError as err:  # FoxgloveError: the bind failed
            detail = str(err).removeprefix("FoxgloveError: ")
            if "os error 99" in detail:  # EADDRNOTAVAIL
                detail = f"{host} is not an address of this machine; serve on one of its own ({detail})"
            elif "lookup address" in detail:
                detail = f"cannot resolve host {host!r} ({detail})"
            raise ConfigError(f"--live {host}:{port}: {detail}") from err
        self.host, self.port = host, int(self.server.port)
        self.backlog = backlog

    @property
    def address(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    @property
    def clients(self) -> int:
        """How many clients watched the run so far (had a message on a channel they subscribed to)."""
        with self._lock:
            return len(self._watched)

    def connected(self) -> int:
        """How many clients are connected now (see the module doc for how they are counted)."""
        tcp = established(self.port)
        with self._lock:
            now = len(self._clients) if tcp is None else tcp
            self._peak = max(self._peak, now)
        return now

    def status(self, **values: str) -> None:
        """Read-only parameters a client sees (the input being run, the model, the state)."""
        with self._lock:
            self._params.update({f"graspbag.{k}": v for k, v in values.items()})

    def _seen(self, client: int) -> None:
        with self._lock:
            self._clients.add(client)
            self._lock.notify_all()

    def _subscribe(self, client: int, channel: int, on: bool) -> None:
        with self._lock:
            self._clients.add(client)
            subs = self._subscribed.setdefault(channel, set())
            (subs.add if on else subs.discard)(client)
            self._lock.notify_all()

    def wait_for_client(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for a first client to connect; whether one did. A connection the SDK
        does not know yet (its WebSocket handshake under way, or a client that asks for nothing) gets
        up to :data:`HANDSHAKE_S` more, so that the first channels are advertised to it."""
        deadline = time.monotonic() + timeout_s
        while not self.connected():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            with self._lock:  # woken early by a client that asks for something
                self._lock.wait(min(left, POLL_S))
        known = time.monotonic() + HANDSHAKE_S
        with self._lock:
            while not self._clients and time.monotonic() < known:
                self._lock.wait(min(known - time.monotonic(), POLL_S))
        return True

    def before_reading(self, what: str) -> None:
        """Called before a recording is read: the first time, wait up to :attr:`wait_s` for a client."""
        self.status(input=what, state="running")
        if not self._waited and self.wait_s > 0:
            t0 = time.monotonic()
            self.wait_for_client(self.wait_s)
            self.waited_s = round(time.monotonic() - t0, 3)
        self._waited = True

    def channel(
        self, topic: str, encoding: str, schema_name: str, schema_encoding: str, schema: bytes
    ) -> Any:
        """The live channel of an output channel (one per topic, encoding and schema, over recordings)."""
        key = (topic, encoding, schema_name, schema_encoding, schema)
        with self._lock:
            found = self._channels.get(key)
            if found is not None:
                return found
            ch = self._new_channel(key)
            watching = set(self._clients)
            if watching or self.connected():
                ch = self._advertised(ch, key, watching)
            self._channels[key] = ch
            return ch

    def _advertised(self, ch: Any, key: tuple[str, str, str, str, bytes], watching: set[int]) -> Any:
        """``ch`` or the channel that replaced it, once the clients have subscribed (the lock held).

        foxglove-sdk sends a client the advertisement before it records the channel as advertised to
        that client, so a subscription that arrives in between is refused ("Unknown channel ID"), and the
        viewer does not ask again; on a loaded machine that is one new channel in a few. So a channel
        the clients did not take within :data:`SETTLE_S` is advertised anew: once whoever is watching,
        and again, after waits that double (a viewer slow to ask gets there), for as long as a client
        that surely wants it is missing, within :data:`TOPIC_SETTLE_S` in all."""
        topic = key[0]
        if self._settle(ch, watching, topic, SETTLE_S):
            return ch
        end, wait = time.monotonic() + TOPIC_SETTLE_S, SETTLE_S
        while True:
            ch.close()
            ch = self._new_channel(key)
            left = end - time.monotonic()
            if self._settle(ch, watching, topic, max(min(wait, left), 0.0)):
                return ch
            missing = self._wanting(topic) - self._subscribed.get(ch.id(), set())
            if not missing or time.monotonic() >= end:
                return ch
            wait *= 2

    def _wanting(self, topic: str) -> set[int]:
        """The clients that surely want a new channel of ``topic`` (the lock held): those subscribed now
        to another channel of it or to every channel so far; before any channel, every client known."""
        if not self._channels:  # every client known, unless one of them has left (more known than connected)
            return set(self._clients) if len(self._clients) <= self.connected() else set()
        subscribed = [(t, self._subscribed.get(ch.id(), set())) for (t, *_), ch in self._channels.items()]
        every = set.intersection(*(s for _, s in subscribed))
        return every.union(*(s for t, s in subscribed if t == topic))

    def _new_channel(self, key: tuple[str, str, str, str, bytes]) -> Any:
        topic, encoding, schema_name, schema_encoding, schema = key
        return self._fg.Channel(
            topic,
            schema=self._fg.Schema(name=schema_name, encoding=schema_encoding, data=schema),
            message_encoding=encoding,
            context=self.context,
        )

    def _settle(self, ch: Any, watching: set[int], topic: str, wanted_s: float) -> bool:
        """Wait (the lock held) up to :data:`SETTLE_S` for the clients known (``watching``), and as many
        as are connected, to subscribe to ``ch``, and up to ``wanted_s`` for those that surely want it
        (:meth:`_wanting`); whether they all did."""
        start = time.monotonic()
        while True:
            subscribed = self._subscribed.get(ch.id(), set())
            wanted = self._wanting(topic) <= subscribed  # read again: one that left counts no more
            if wanted and watching <= subscribed and len(subscribed) >= self.connected():
                return True
            left = start + (SETTLE_S if wanted else wanted_s) - time.monotonic()
            if left <= 0:
                return False
            self._lock.wait(min(left, POLL_S))

    def publish(self, channel: Any, log_time_ns: int, data: bytes) -> None:
        # Read without the lock (a channel's settle holds it for seconds): the subset test is one
        # C call on ints, which no other thread interleaves with; the update takes the lock.
        subscribed = self._subscribed.get(channel.id())
        if subscribed and not subscribed <= self._watched:
            with self._lock:
                self._watched |= subscribed
        channel.log(data, log_time=log_time_ns)
        self.published += 1

    def record(self) -> dict[str, Any]:
        """What the run's summary says about the live view."""
        self.connected()  # the peak, with whoever is connected at the end
        return {
            "address": self.address,
            "clients": self.clients,  #: clients that watched: had messages on channels they subscribed to
            "connections_peak": self._peak,
            "waited_s": self.waited_s,  #: the wait for a first client (--live-wait), None without one
            "backlog": self.backlog,
            "published": self.published,  #: messages handed to the server (a slow client may drop some)
        }

    def close(self) -> None:
        self.server.stop()


def _listener(live: LiveView) -> Any:
    """The SDK's server listener: clients known by id as they ask for parameters or subscribe."""
    from foxglove import Parameter
    from foxglove.websocket import ChannelView, Client, ServerListener

    class Listener(ServerListener):
        def on_get_parameters(
            self, client: Client, param_names: list[str], request_id: str | None = None
        ) -> list[Parameter]:
            live._seen(client.id)
            with live._lock:
                params = dict(live._params)
            return [Parameter(k, value=v) for k, v in params.items() if not param_names or k in param_names]

        def on_subscribe(self, client: Client, channel: ChannelView) -> None:
            live._subscribe(client.id, channel.id, True)

        def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
            live._subscribe(client.id, channel.id, False)

    return Listener()
