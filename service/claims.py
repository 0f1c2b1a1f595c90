"""Several ``monoslam serve`` instances divide the cameras among themselves with zenoh
liveliness tokens; nothing else is exchanged.

Tokens (all under the hermetic chunk ``@fleet``, which ``*`` and ``**`` never match, so a
``monoslam/**`` subscriber or query does not see them):

=========================================  =============================================
``<prefix>/@fleet/instance/<zid>``         this instance is running
``<prefix>/@fleet/claim/<camera>/<zid>``   this instance wants ``camera`` (settling)
``<prefix>/@fleet/owner/<camera>/<zid>``   this instance serves ``camera``
=========================================  =============================================

Rules, applied by every instance to the tokens it sees:

1. An instance claims a camera it has seen (frames within ``seen_timeout_s``) or was
   configured with, when nobody owns it, nobody with a lower zenoh id claims it, and it
   serves fewer than ``max_cameras``.
2. If another instance was ever seen, it waits ``settle_s`` after declaring the claim;
   then, if still nobody owns the camera and no lower zenoh id claims it, it declares the
   owner token, drops the claim and starts serving. Alone, it serves at once. An instance
   that has seen others but has no zenoh link at the moment (its router is gone) claims
   nothing: the owner may well be alive on the other side.
3. An owner that sees another owner of its camera with a lower zenoh id stops serving
   it (this resolves two instances that started at the same moment, or a healed
   network partition).
4. Liveliness tokens vanish with their session: an instance that stops, crashes or is
   killed loses its tokens (at once on a closed TCP link, after the zenoh lease on a
   lost one), and rule 1 gives its cameras to the others.

The lowest zenoh id (compared as a number) wins every tie. An established owner is not
displaced by a newcomer with a lower id (rule 1 only claims unowned cameras).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from .callbacks import CallbackFailures, guarded

log = logging.getLogger(__name__)

FLEET = "@fleet"


def zid_rank(zid: str) -> int:
    """A zenoh id (hex string) as a number, for the lowest-id-wins tie-break."""
    try:
        return int(zid, 16)
    except ValueError:
        return 1 << 256  # never wins


def parse_fleet_key(prefix: str, key: str) -> tuple[str, str | None, str] | None:
    """``(kind, camera or None, zid)`` of a fleet token key, or None if it is not one."""
    head = f"{prefix}/{FLEET}/"
    if not key.startswith(head):
        return None
    parts = key[len(head):].split("/")
    if len(parts) == 2 and parts[0] == "instance":
        return "instance", None, parts[1]
    if len(parts) == 3 and parts[0] in ("claim", "owner"):
        return parts[0], parts[1], parts[2]
    return None


class CameraClaims:
    """This instance's side of the rules in the module docstring.

    Args:
        session: the zenoh session (its zenoh id is this instance's id).
        prefix: the service key prefix.
        max_cameras: cameras served at most.
        on_acquire: called (from :meth:`offer`'s or :meth:`tick`'s thread) when this
            instance starts owning a camera; returns False if it could not start it.
        on_release: called when this instance must stop serving a camera (rule 3).
        on_claim: called when this instance has just claimed a camera (before it may
            own it: the node prepares for it meanwhile).
        configured: cameras this instance may serve (empty: any camera seen).
    """

    def __init__(self, session: zenoh.Session, prefix: str, max_cameras: int,
                 on_acquire: Callable[[str], bool], on_release: Callable[[str], None], *,
                 configured: tuple[str, ...] = (), settle_s: float = 0.25,
                 seen_timeout_s: float = 2.0, failures: CallbackFailures | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 on_claim: Callable[[str], None] | None = None) -> None:
        self._session = session
        self._prefix = prefix
        self.zid = str(session.zid())
        self._max = max_cameras
        self._on_acquire = on_acquire
        self._on_release = on_release
        self._on_claim = on_claim
        self._configured = configured
        self._settle_s = settle_s
        self._seen_timeout_s = seen_timeout_s
        self._failures = failures or CallbackFailures(log)
        self._clock = clock
        self._lock = threading.RLock()
        self._instances: set[str] = set()
        self._owners: dict[str, set[str]] = {}
        self._claims: dict[str, set[str]] = {}
        self._mine: dict[str, Any] = {}  # camera -> owner token
        self._pending: dict[str, tuple[Any, float]] = {}  # camera -> (claim token, due)
        self._seen: dict[str, float] = {}
        self._declared: list[Any] = []
        self._closed = False
        self.acquired = 0
        self.released = 0
        self.wake = threading.Event()
        self._ever_others = False  # another instance was seen at some point

    # ------------------------------------------------------------------ lifecycle
    def start(self, initial_timeout_s: float = 0.5) -> None:
        """Announce this instance, learn the tokens alive now, follow their changes."""
        lv = self._session.liveliness()
        fleet = f"{self._prefix}/{FLEET}/**"
        self._declared.append(lv.declare_token(f"{self._prefix}/{FLEET}/instance/{self.zid}"))
        self._declared.append(lv.declare_subscriber(
            fleet, guarded("fleet-liveliness", self._failures, self._on_token), history=True))
        for reply in lv.get(fleet, timeout=initial_timeout_s):
            if reply.ok is not None:
                self._apply(str(reply.ok.key_expr), alive=True)

    def close(self) -> None:
        """Give up every camera and announce it (undeclared tokens: the others take
        over at once)."""
        with self._lock:
            self._closed = True
            tokens = [t for t, _ in self._pending.values()] + list(self._mine.values())
            self._pending.clear()
            self._mine.clear()
        for token in [*tokens, *reversed(self._declared)]:
            with contextlib.suppress(zenoh.ZError):
                token.undeclare()
        self._declared.clear()

    # ------------------------------------------------------------------ views
    @property
    def served(self) -> list[str]:
        with self._lock:
            return sorted(self._mine)

    def owners(self, camera: str) -> set[str]:
        with self._lock:
            return set(self._owners.get(camera, ()))

    def others_alive(self) -> bool:
        with self._lock:
            return bool(self._instances - {self.zid})

    # ------------------------------------------------------------------ tokens
    def _on_token(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        camera = self._apply(str(sample.key_expr), alive)
        if camera is not None:
            # an owner or claimant came or vanished: the node's fleet thread ticks now
            # (tokens are not declared from inside zenoh's liveliness callback)
            self.wake.set()

    def _apply(self, key: str, alive: bool) -> str | None:
        parsed = parse_fleet_key(self._prefix, key)
        if parsed is None:
            return None
        kind, camera, zid = parsed
        with self._lock:
            if kind == "instance":
                (self._instances.add if alive else self._instances.discard)(zid)
                if alive and zid != self.zid:
                    self._ever_others = True
                return None
            assert camera is not None
            table = self._owners if kind == "owner" else self._claims
            holders = table.setdefault(camera, set())
            (holders.add if alive else holders.discard)(zid)
            if not holders:
                del table[camera]
        return camera

    # ------------------------------------------------------------------ decisions
    def _wanted(self, camera: str, now: float) -> bool:
        if self._configured:
            return camera in self._configured
        seen = self._seen.get(camera)
        return seen is not None and now - seen <= self._seen_timeout_s

    def offer(self, camera: str) -> bool:
        """A frame of ``camera`` arrived (or it is configured): True if this instance
        serves it now (it may have just claimed and acquired it)."""
        now = self._clock()
        with self._lock:
            self._seen[camera] = now
            if camera in self._mine:
                return True
            if camera in self._pending or self._closed:
                return False
        self._try_claim(camera, now)
        with self._lock:
            return camera in self._mine

    def starting(self, camera: str) -> bool:
        """This instance owns ``camera`` or is about to (an immediate claim that another
        thread is resolving)."""
        with self._lock:
            if camera in self._mine:
                return True
            pending = self._pending.get(camera)
            return pending is not None and pending[1] <= self._clock()

    def takeover_candidates(self) -> list[str]:
        """Cameras another instance serves that this one would claim if their owner went
        (wanted: seen or configured; not its own; room for one more), by name."""
        now = self._clock()
        with self._lock:
            if self._closed or len(self._mine) + len(self._pending) >= self._max:
                return []
            return sorted(c for c in self._owners
                          if c not in self._mine and c not in self._pending
                          and self._others(self._owners, c) and self._wanted(c, now))

    def next_due_s(self) -> float | None:
        """Seconds until the earliest pending claim is due (0 if one is), None without
        any: the fleet thread ticks then rather than a tick period later."""
        now = self._clock()
        with self._lock:
            dues = [due for _, due in self._pending.values()]
        return max(0.0, min(dues) - now) if dues else None

    def _others(self, table: dict[str, set[str]], camera: str) -> set[str]:
        return table.get(camera, set()) - {self.zid}

    def _try_claim(self, camera: str, now: float) -> None:
        with self._lock:
            if (self._closed or camera in self._mine or camera in self._pending
                    or len(self._mine) + len(self._pending) >= self._max
                    or self._others(self._owners, camera)):
                return
            mine = zid_rank(self.zid)
            if any(zid_rank(z) < mine for z in self._others(self._claims, camera)):
                return
            if self._ever_others and not self._connected():
                return  # cut off (e.g. the router is gone): the owner may be alive
            token = self._session.liveliness().declare_token(
                f"{self._prefix}/{FLEET}/claim/{camera}/{self.zid}")
            # serve at once only if no other instance was ever seen; after a network
            # outage the others' tokens come back a moment after the connection
            alone = not self._ever_others and not (self._instances - {self.zid})
            self._pending[camera] = (token, now if alone else now + self._settle_s)
        if self._on_claim is not None:
            try:
                self._on_claim(camera)
            except Exception as exc:
                self._failures.record("claim", exc)
        self._resolve(now)

    def _connected(self) -> bool:
        """This session has a zenoh link to some router or peer."""
        info = self._session.info
        try:
            return bool(list(info.routers_zid()) or list(info.peers_zid()))
        except zenoh.ZError:
            return False

    def _resolve(self, now: float) -> None:
        """Pending claims that are due become ownership, or are withdrawn."""
        acquire: list[str] = []
        withdrawn: list[Any] = []
        with self._lock:
            mine = zid_rank(self.zid)
            for camera, (token, due) in list(self._pending.items()):
                if due > now:
                    continue
                del self._pending[camera]
                lower = any(zid_rank(z) < mine for z in self._others(self._claims, camera))
                if self._closed or self._others(self._owners, camera) or lower:
                    withdrawn.append(token)
                    continue
                self._mine[camera] = self._session.liveliness().declare_token(
                    f"{self._prefix}/{FLEET}/owner/{camera}/{self.zid}")
                withdrawn.append(token)
                acquire.append(camera)
        for token in withdrawn:
            with contextlib.suppress(zenoh.ZError):
                token.undeclare()
        for camera in acquire:
            ok = False
            try:
                ok = self._on_acquire(camera)
            except Exception as exc:
                self._failures.record("acquire", exc)
            if ok:
                self.acquired += 1
                log.info("instance %s: serving camera %s", self.zid, camera)
            else:
                self._drop_ownership(camera)

    def _drop_ownership(self, camera: str) -> None:
        with self._lock:
            token = self._mine.pop(camera, None)
        if token is not None:
            with contextlib.suppress(zenoh.ZError):
                token.undeclare()

    def tick(self) -> None:
        """Resolve due claims, give up cameras a lower id also owns (rule 3), claim
        wanted cameras nobody owns. Called periodically and on token changes."""
        now = self._clock()
        self._resolve(now)
        release: list[str] = []
        with self._lock:
            mine = zid_rank(self.zid)
            for camera in list(self._mine):
                if any(zid_rank(z) < mine for z in self._others(self._owners, camera)):
                    release.append(camera)
            candidates = [c for c in set(self._seen) | set(self._configured)
                          if c not in self._mine and c not in self._pending
                          and self._wanted(c, now) and not self._others(self._owners, c)]
        for camera in release:
            log.warning("instance %s: camera %s is also served by a lower zenoh id; "
                        "releasing it", self.zid, camera)
            self._drop_ownership(camera)
            self.released += 1
            try:
                self._on_release(camera)
            except Exception as exc:
                self._failures.record("release", exc)
        for camera in sorted(candidates, key=lambda c: (c not in self._configured, c)):
            self._try_claim(camera, now)

    def release(self, camera: str, forget: bool = False) -> None:
        """Stop owning ``camera`` (e.g. its pipeline failed); others may take it. With
        ``forget`` it is no longer wanted either until its next frame (an idle camera)."""
        if forget:
            with self._lock:
                self._seen.pop(camera, None)
        self._drop_ownership(camera)
