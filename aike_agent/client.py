"""The AIKE agent's client for the PIKE server: HTTP calls and a reconnecting live session.

``PikeClient`` wraps the ``/api/v1`` routes with httpx (explicit timeouts everywhere) and turns
every error answer into the shared exception tree (``shared.errors``: ``PlaceLeased``,
``StaleFencing``, ``GatewayBusy``, ``Halted``, ``NotAuthorized`` ...); a server that does not
answer raises ``ServerUnavailable``. Pass ``http=`` (any ``httpx.Client``, e.g. Starlette's
``TestClient(app)``) or ``transport=`` to run it against an app in-process.

``AgentSession`` keeps the agent's websocket open in a background thread, reconnecting with
backoff; it hands every server message (``command``, ``map_updated``, ...) to ``on_message``
and remembers the latest commanded state, which the server re-sends on every reconnect. A quiet
session pings every ``heartbeat_s`` so the server does not mark the agent lost.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import httpx

from shared.errors import NotAuthorized, PikeError, ServerUnavailable, error_from_payload
from shared.grid import OccupancyGrid

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT = httpx.Timeout(10.0, connect=3.0)
API = "/api/v1"
#: the close code with which the server ends a session whose token it refuses (revoked,
#: expired): the agent must stop, and not dial again
CLOSE_NOT_AUTHORIZED = 4401
#: the longest reason the server keeps for a failed gateway crossing (characters; the
#: server's ``schemas.REASON_MAX_CHARS``): longer ones are cut here, not refused there
REASON_MAX_CHARS = 200


@dataclass(frozen=True)
class Registration:
    """A freshly registered agent; keep ``token``, the server shows it only once."""

    id: int
    name: str
    token: str


@dataclass(frozen=True)
class Lease:
    """A granted refinement token or gateway reservation."""

    kind: str
    resource_id: int
    fencing: int
    expires_at: datetime
    ttl_s: float

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Lease:
        return cls(
            kind=d["kind"],
            resource_id=int(d["resource_id"]),
            fencing=int(d["fencing"]),
            expires_at=datetime.fromisoformat(d["expires_at"]),
            ttl_s=float(d["ttl_s"]),
        )


@dataclass(frozen=True)
class StoredMap:
    """One map version from the library."""

    place_id: int
    version: int
    grid: OccupancyGrid
    author: str | None
    created_at: datetime


class PikeClient:
    """Synchronous client for the PIKE HTTP API."""

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        timeout: httpx.Timeout | float = DEFAULT_TIMEOUT,
        transport: httpx.BaseTransport | None = None,
        http: httpx.Client | None = None,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.token = token
        self._own = http is None
        self._http = http or httpx.Client(base_url=self.base_url, timeout=timeout,
                                          transport=transport)

    def close(self) -> None:
        if self._own:
            self._http.close()

    def __enter__(self) -> PikeClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- plumbing -----------------------------------------------------------------------
    def request(self, method: str, path: str, *, json_body: Any = None,
                params: dict[str, Any] | None = None, token: str | None = None) -> httpx.Response:
        """One call; raises the shared error for any non-2xx answer."""
        key = token or self.token
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        url = path if path in ("/healthz", "/metrics") else f"{API}{path}"
        try:
            resp = self._http.request(method, url, json=json_body, params=params,
                                      headers=headers)
        except httpx.TimeoutException as exc:
            raise ServerUnavailable(f"{self.base_url} did not answer in time") from exc
        except httpx.TransportError as exc:
            raise ServerUnavailable(f"cannot reach {self.base_url}: {exc}") from exc
        if resp.status_code >= 400:
            try:
                payload = resp.json()
            except ValueError:
                payload = {"detail": resp.text[:200]}
            raise error_from_payload(resp.status_code, payload)
        return resp

    def _json(self, method: str, path: str, body: Any = None, **kw: Any) -> Any:
        resp = self.request(method, path, json_body=body, **kw)
        return resp.json() if resp.content else None

    # --- agents -------------------------------------------------------------------------
    def register(self, name: str, fleet_key: str) -> Registration:
        """Register with the fleet key; the client then acts with the new token."""
        d = self._json("POST", "/agents", {"name": name}, token=fleet_key)
        self.token = d["token"]
        return Registration(int(d["id"]), d["name"], d["token"])

    def agents(self) -> list[dict[str, Any]]:
        return list(self._json("GET", "/agents"))

    def positions(self, place_id: int) -> list[dict[str, Any]]:
        """Where the agents in a place say they stand: agent_id, state, x, y, theta."""
        return list(self._json("GET", f"/places/{place_id}/positions"))

    def agent(self, agent_id: int) -> dict[str, Any]:
        return dict(self._json("GET", f"/agents/{agent_id}"))

    def put_state(self, agent_id: int, mode: str, *, place_id: int | None = None,
                  x: float | None = None, y: float | None = None, theta: float | None = None,
                  battery: float | None = None, status: dict[str, Any] | None = None
                  ) -> dict[str, Any]:
        """Report mode, place and pose."""
        body = _state_body(mode, place_id, x, y, theta, battery, status)
        return dict(self._json("PUT", f"/agents/{agent_id}/state", body))

    def command(self, agent_id: int, command: str) -> dict[str, Any]:
        """Operator: pause / resume / halt one agent."""
        return dict(self._json("POST", f"/agents/{agent_id}/commands", {"command": command}))

    def command_all(self, command: str) -> dict[str, Any]:
        """Operator: pause / resume / halt every agent."""
        return dict(self._json("POST", "/commands", {"command": command}))

    def order(self, agent_id: int, mode: str, goal: int | str | None = None) -> dict[str, Any]:
        """Operator: a new job for one agent (``goal``: a place id as int, or its name)."""
        body: dict[str, Any] = {"mode": mode}
        if goal is not None:
            body["goal"] = goal
        return dict(self._json("POST", f"/agents/{agent_id}/orders", body))

    # --- places and maps ----------------------------------------------------------------
    def create_place(self, name: str, *, gps: tuple[float, float] | None = None,
                     flags: list[str] | None = None, features: dict[str, Any] | None = None
                     ) -> dict[str, Any]:
        body: dict[str, Any] = {"name": name}
        if gps is not None:
            body["gps"] = {"lat": gps[0], "lon": gps[1]}
        if flags:
            body["flags"] = list(flags)
        if features:
            body["features"] = dict(features)
        return dict(self._json("POST", "/places", body))

    def rename_place(self, place_id: int, name: str) -> dict[str, Any]:
        """Give a place a new name (the operator, or the agent holding its token)."""
        return dict(self._json("PATCH", f"/places/{place_id}", {"name": name}))

    def places(self, name: str | None = None) -> list[dict[str, Any]]:
        """Every place, or the one with this name ([] when there is none)."""
        params = {"name": name} if name is not None else None
        return list(self._json("GET", "/places", params=params))

    def place(self, place_id: int) -> dict[str, Any]:
        return dict(self._json("GET", f"/places/{place_id}"))

    def acquire_lease(self, place_id: int) -> Lease:
        """The place's refinement token; PlaceLeased (with .holder) when another has it."""
        return Lease.from_json(self._json("POST", f"/places/{place_id}/lease"))

    def renew_lease(self, place_id: int) -> Lease:
        return Lease.from_json(self._json("PUT", f"/places/{place_id}/lease"))

    def release_lease(self, place_id: int) -> None:
        self.request("DELETE", f"/places/{place_id}/lease")

    def post_map(self, place_id: int, grid: OccupancyGrid, fencing: int) -> int:
        """Append a map version (StaleFencing unless ``fencing`` is the live grant's)."""
        body = {**grid.to_wire(), "fencing": fencing}
        return int(self._json("POST", f"/places/{place_id}/maps", body)["version"])

    def maps(self, place_id: int) -> list[dict[str, Any]]:
        """The place's map history (metadata, oldest first)."""
        return list(self._json("GET", f"/places/{place_id}/maps"))

    def map(self, place_id: int, version: int | None = None) -> StoredMap:
        """One version (None: the newest); fetching it subscribes to map_updated news."""
        which = "latest" if version is None else str(version)
        d = self._json("GET", f"/places/{place_id}/maps/{which}")
        return StoredMap(
            place_id=int(d["place_id"]),
            version=int(d["version"]),
            grid=OccupancyGrid.from_wire(d),
            author=d.get("author"),
            created_at=datetime.fromisoformat(d["created_at"]),
        )

    # --- gateways ------------------------------------------------------------------------
    def create_gateway(self, place_a: int, x: float, y: float, width: float, *,
                       place_b: int | None = None, x_b: float | None = None,
                       y_b: float | None = None, direction: float | None = None,
                       confidence: float | None = None) -> dict[str, Any]:
        """Register a doorway of ``place_a`` at (x, y) in its frame; ``direction``: the
        heading across it (radians, CCW from east), ``confidence``: the detector's (0..1)."""
        body: dict[str, Any] = {"place_a": place_a, "x": x, "y": y, "width": width}
        for k, v in (("place_b", place_b), ("x_b", x_b), ("y_b", y_b),
                     ("direction", direction), ("confidence", confidence)):
            if v is not None:
                body[k] = v
        return dict(self._json("POST", "/gateways", body))

    def gateways(self, place_id: int | None = None, *, impassable: bool | None = None
                 ) -> list[dict[str, Any]]:
        """Every gateway (or one place's), each with its reservation and failed crossings
        (``impassable``, ``impassable_reason``, ``failures``); ``impassable`` filters."""
        params: dict[str, Any] = {}
        if place_id is not None:
            params["place_id"] = place_id
        if impassable is not None:
            params["impassable"] = "true" if impassable else "false"
        return list(self._json("GET", "/gateways", params=params or None))

    def report_gateway_failure(self, gateway_id: int, reason: str) -> dict[str, Any]:
        """Tell the server this agent could not cross the doorway, and why; any text will do
        (an exception's message): it is made one line and cut to ``REASON_MAX_CHARS``.
        Answers the gateway as the server now has it."""
        body = {"reason": one_line_reason(reason)}
        return dict(self._json("POST", f"/gateways/{gateway_id}/failures", body))

    def clear_gateway_failures(self, gateway_id: int) -> dict[str, Any]:
        """Operator: forget the doorway's failed crossings, so the fleet tries it again."""
        return dict(self._json("DELETE", f"/gateways/{gateway_id}/failures"))

    def link_gateway(self, gateway_id: int, place_b: int, x_b: float, y_b: float
                     ) -> dict[str, Any]:
        """Say where a doorway leads, while holding its reservation (after crossing it)."""
        body = {"place_b": place_b, "x_b": x_b, "y_b": y_b}
        return dict(self._json("PUT", f"/gateways/{gateway_id}", body))

    def reserve_gateway(self, gateway_id: int) -> Lease:
        """Reserve a doorway before passing; GatewayBusy (with .holder) when taken."""
        return Lease.from_json(self._json("POST", f"/gateways/{gateway_id}/reservation"))

    def renew_reservation(self, gateway_id: int) -> Lease:
        return Lease.from_json(self._json("PUT", f"/gateways/{gateway_id}/reservation"))

    def release_gateway(self, gateway_id: int) -> None:
        self.request("DELETE", f"/gateways/{gateway_id}/reservation")

    def leases(self) -> list[dict[str, Any]]:
        return list(self._json("GET", "/leases"))

    def healthz(self) -> dict[str, Any]:
        return dict(self._json("GET", "/healthz"))


def _state_body(mode: str, place_id: int | None, x: float | None, y: float | None,
                theta: float | None, battery: float | None, status: dict[str, Any] | None
                ) -> dict[str, Any]:
    body: dict[str, Any] = {"mode": mode, "place_id": place_id, "x": x, "y": y, "theta": theta}
    if battery is not None:
        body["battery"] = battery
    if status is not None:
        body["status"] = status
    return body


def one_line_reason(text: str) -> str:
    """``text`` as the server takes a reason: whitespace and control characters run
    together into single spaces, at most ``REASON_MAX_CHARS`` (cut with an ellipsis), never
    empty."""
    clean = "".join(" " if c.isspace() or not c.isprintable() else c for c in text)
    clean = " ".join(clean.split()) or "no reason given"
    if len(clean) > REASON_MAX_CHARS:
        clean = clean[:REASON_MAX_CHARS - 1].rstrip() + "…"
    return clean


def ws_url(base_url: str, path: str) -> str:
    """``http(s)://host`` + path as a ``ws(s)://`` URL."""
    base = base_url.rstrip("/")
    if base.startswith("https://"):
        base = "wss://" + base[len("https://"):]
    elif base.startswith("http://"):
        base = "ws://" + base[len("http://"):]
    return base + path


Connect = Callable[..., Any]


class AgentSession:
    """The agent's websocket session in a background thread, reconnecting with backoff."""

    def __init__(
        self,
        base_url: str,
        agent_id: int,
        token: str,
        *,
        on_message: Callable[[dict[str, Any]], None] | None = None,
        connect: Connect | None = None,
        open_timeout_s: float = 5.0,
        backoff_s: tuple[float, float] = (0.1, 5.0),
        heartbeat_s: float = 10.0,
    ) -> None:
        self.url = ws_url(base_url, f"{API}/agents/{agent_id}/session")
        self.agent_id = agent_id
        self._token = token
        self._on_message = on_message
        self._connect = connect
        self._open_timeout_s = open_timeout_s
        self._backoff_s = backoff_s
        #: a quiet session pings this often, so the server keeps the agent "running", not lost.
        self._heartbeat_s = heartbeat_s
        self._last_sent = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ws: Any = None
        self._lock = threading.Lock()
        self.connected = threading.Event()
        self.messages: queue.Queue[dict[str, Any]] = queue.Queue()
        self.commanded: str | None = None
        self.command_version = -1
        self.connects = 0
        self.error: PikeError | None = None

    def start(self) -> AgentSession:
        """Open the session in the background (returns at once)."""
        self._thread = threading.Thread(target=self._run, name=f"pike-session-{self.agent_id}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the session and wait for the thread."""
        self._stop.set()
        with self._lock:
            ws = self._ws
        if ws is not None:
            with contextlib.suppress(Exception):
                ws.close()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def wait_ended(self, timeout_s: float) -> bool:
        """Wait until the session's thread ends (stopped, or the token refused); whether it
        did within ``timeout_s``."""
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self._thread is None or not self._thread.is_alive()

    def __enter__(self) -> AgentSession:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def send(self, msg: dict[str, Any]) -> bool:
        """Send one message now; False when not connected (state is sent again anyway)."""
        with self._lock:
            ws = self._ws
        if ws is None:
            return False
        try:
            ws.send(json.dumps(msg))
        except Exception:
            return False
        self._last_sent = time.monotonic()
        return True

    def send_state(self, mode: str, *, place_id: int | None = None, x: float | None = None,
                   y: float | None = None, theta: float | None = None,
                   battery: float | None = None, status: dict[str, Any] | None = None,
                   seq: int | None = None) -> bool:
        """Report mode, place and pose over the session."""
        body = {"type": "state", **_state_body(mode, place_id, x, y, theta, battery, status)}
        if seq is not None:
            body["seq"] = seq
        return self.send(body)

    def wait_for(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float = 5.0
                 ) -> dict[str, Any]:
        """The next queued message that satisfies ``pred`` (TimeoutError after ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no matching message from the server")
            try:
                msg = self.messages.get(timeout=left)
            except queue.Empty:
                continue
            if pred(msg):
                return msg

    def _dial(self) -> Any:
        if self._connect is not None:
            return self._connect(self.url, additional_headers={
                "Authorization": f"Bearer {self._token}"}, open_timeout=self._open_timeout_s)
        from websockets.sync.client import connect

        return connect(self.url, additional_headers={"Authorization": f"Bearer {self._token}"},
                       open_timeout=self._open_timeout_s, close_timeout=2.0)

    def _handle(self, msg: dict[str, Any]) -> None:
        if msg.get("type") == "command":
            self.commanded = msg.get("state")
            self.command_version = int(msg.get("version", -1))
        if self._on_message is not None:
            try:
                self._on_message(msg)
            except Exception:
                log.exception("on_message failed")
        self.messages.put(msg)

    def _run(self) -> None:
        from websockets.exceptions import InvalidStatus

        delay = self._backoff_s[0]
        while not self._stop.is_set():
            try:
                ws = self._dial()
            except InvalidStatus as exc:
                code = exc.response.status_code
                if code in (401, 403):
                    self._refused(f"the server refused the session (HTTP {code})")
                    return
                log.warning("session handshake failed: HTTP %s", code)
            except Exception as exc:  # refused, reset, timeout: the server may come back
                log.info("session connect failed: %s", exc)
            else:
                delay = self._backoff_s[0]
                if self._serve(ws):
                    return
            if self._stop.wait(delay):
                return
            delay = min(delay * 2, self._backoff_s[1])

    def _refused(self, why: str) -> None:
        """The server refuses this agent's token: say so (as a ``revoked`` message, which
        stops the agent for good) and do not try again."""
        self.error = NotAuthorized(why)
        log.error("PIKE: %s; not retrying", why)
        self._handle({"type": "revoked", "detail": why})

    def _serve(self, ws: Any) -> bool:
        """Serve one connection until it closes; True when the server closed it because it
        refuses the token (close code 4401: revoked, expired), so it must not be redialled."""
        from websockets.exceptions import ConnectionClosed

        with self._lock:
            self._ws = ws
        self.connects += 1
        self.connected.set()
        try:
            self._last_sent = time.monotonic()
            while not self._stop.is_set():
                if time.monotonic() - self._last_sent > self._heartbeat_s:
                    self.send({"type": "ping"})
                try:
                    raw = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                try:
                    msg = json.loads(raw)
                except ValueError:
                    continue
                if isinstance(msg, dict):
                    self._handle(msg)
        except ConnectionClosed as exc:  # closed by the server or the network
            if exc.rcvd is not None and exc.rcvd.code == CLOSE_NOT_AUTHORIZED:
                self._refused(f"the server closed the session: {exc.rcvd.reason or 'revoked'}")
                return True
            log.info("session closed: %s", exc)
        except Exception as exc:  # the network
            log.info("session closed: %s", exc)
        finally:
            self.connected.clear()
            with self._lock:
                self._ws = None
            with contextlib.suppress(Exception):
                ws.close()
        return False
