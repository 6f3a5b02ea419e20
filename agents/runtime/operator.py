"""The operator's client: the actions a person or a script takes on a fleet, in one place.

Send a path and wait for its leader's answer, e-stop the fleet, resume named latches, and read the
status table. ``convoy ground``'s one-shot tools, the operator's page, the demo and the tests all
act through an :class:`Operator` over a :class:`~convoy.agents.runtime.station.GroundStation`
that listens for it.

The rule that a station serves only what its leader accepted lives here and in the station: the
client has its station remember a path after the leader's ack, never before, so a refused,
unanswered or unsendable path leaves what was served as it was; the station does the same for a
path it hears on the key from anyone else.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from convoy.agents.core.safety import new_latch_id
from convoy.agents.runtime.station import SETTLE_AFTER, GroundStation
from convoy.protocol import keys
from convoy.protocol.bus import Bus, Publisher
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import EStop, Message, Path, Resume
from convoy.protocol.text import printable

__all__ = ["STALE_AFTER", "Operator"]

#: A row whose last status is older than this (s, on the station's clock) shows ``stale``: two
#: status periods, so a frozen or dead agent's row says ``tracking`` for at most a second.
STALE_AFTER = 1.0

#: Times an e-stop or a resume is sent: a wireless stop request must survive a lost packet (one
#: id is one latch, so a repeat changes nothing at the robot).
REPEATS = 3

#: s between sends of an e-stop while some live process does not report its latch yet.
RESEND = 0.25
#: s an e-stop's sender listens at least before it believes every live process heard it: a peer
#: it has not connected to yet is neither reachable nor known to be alive.
ESTOP_SETTLE = 1.0


class Operator:
    """The operator's actions on ``fleet`` over ``bus``.

    ``station``: the station that listens for the answers (paths, latches, the status table); an
    e-stop and a resume of named latches need none. ``publisher``: a long-lived caller's own
    COMMAND publisher on the e-stop key, declared ahead (a fresh one first waits, up to 0.5 s, to
    match its subscribers); None: the bus's.
    """

    def __init__(
        self,
        bus: Bus,
        fleet: str,
        station: GroundStation | None = None,
        *,
        publisher: Publisher | None = None,
    ) -> None:
        self.bus = bus
        self.fleet = fleet
        self._station = station
        self.publisher = publisher

    @classmethod
    def of(cls, station: GroundStation, *, publisher: Publisher | None = None) -> Operator:
        """The operator of ``station``'s fleet, on its bus."""
        return cls(station.bus, station.fleet, station, publisher=publisher)

    @property
    def station(self) -> GroundStation:
        if self._station is None:
            raise ConfigError("this operator has no station to hear the fleet's answers")
        return self._station

    def wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Poll the station until ``predicate()`` holds (True) or ``timeout`` s pass (False)."""
        give_up = time.monotonic() + timeout
        while True:
            self.station.poll()
            if predicate():
                return True
            if time.monotonic() > give_up:
                return False
            self.bus.wakeup.wait(0.05)
            self.bus.wakeup.clear()

    # -- paths ----------------------------------------------------------------------------------
    def send_path(self, leader: str, path: Path, *, wait: float = 5.0) -> Path:
        """Check ``path`` for the robot, check the leader is alive, send it, wait for its answer.

        Raises ConfigError/InfeasibleError before anything is sent (an infeasible path, no live
        leader) and ConfigError after (no answer within ``wait`` s, or the leader's refusal with
        its reason). Only an accepted path is served to the leader when it restarts.
        """
        from convoy.agents.core.trajectories import trajectory_from_path

        station = self.station
        trajectory_from_path(path, station.spec)  # refuses an infeasible path with the limit
        if not self.wait(lambda: station.is_alive("leader", leader), wait):
            alive = station.alive_robots()
            seen = ", ".join(f"{k} ({'/'.join(sorted(v))})" for k, v in sorted(alive.items()))
            raise ConfigError(
                f"no leader {leader!r} alive in fleet {self.fleet!r} after {wait:.1f} s "
                f"(alive agents: {seen or 'none'})"
            )

        def answered() -> bool:
            return path.path_id in station.robots[leader].path_acks

        # A just-started leader's subscription may not have reached us yet, so a put can find no
        # route: resend until answered (the leader ignores a path_id it already has).
        give_up = time.monotonic() + wait
        while True:
            sent = self.bus.publish(keys.path_key(self.fleet, leader), path)
            if self.wait(answered, min(0.5, max(0.0, give_up - time.monotonic()))):
                break
            if time.monotonic() >= give_up:
                raise ConfigError(
                    f"leader {leader!r} did not acknowledge path {path.path_id} in {wait:.1f} s "
                    f"(heard: {self.seen()})"
                )
        st = station.robots[leader].path_acks[path.path_id]
        # The answer came from the sender bound to the leader's token (the station takes no
        # other); before it is believed, every sender of the role has had a status period to be
        # heard, so a forger's ack that outran the agent's own answer shows as a conflict.
        self.wait(lambda: station.agent_settled(leader), SETTLE_AFTER + 0.25)
        conflict = station.agent_conflict(leader)
        if conflict:
            raise ConfigError(f"leader {leader!r}'s answer cannot be trusted: {conflict}")
        if st.path_refused:
            raise ConfigError(f"leader {leader!r} refused the path: {printable(st.detail)}")
        station.remember_path(leader, path)
        assert isinstance(sent, Path)
        return sent

    # -- stop and resume ------------------------------------------------------------------------
    def _put(self, msg: Message) -> None:
        for _ in range(REPEATS):
            if self.publisher is not None:
                self.publisher.put(msg)
            else:
                self.bus.publish(keys.estop_key(self.fleet), msg)

    def estop(self, reason: str) -> EStop:
        """Stop every robot of the fleet: one new latch, sent :data:`REPEATS` times."""
        msg = EStop(reason=reason, estop_id=new_latch_id())
        self._put(msg)
        return msg

    def resume(self, ids: tuple[int, ...], reason: str = "operator") -> None:
        """Clear the latches ``ids`` (a Resume names what it clears)."""
        self._put(Resume(reason=reason, clears=ids))

    def latches(self) -> dict[int, list[str]]:
        """latch id -> the live processes reporting it, from the statuses the station has."""
        station = self.station
        alive = station.alive_robots()
        out: dict[int, list[str]] = {}
        for rid, view in sorted(station.robots.items()):
            if view.status is not None and rid in alive:
                for latch in view.status.latches:
                    out.setdefault(latch, []).append(rid)
        return out

    def resume_all(self, wait: float, reason: str = "operator") -> tuple[int, ...]:
        """Listen until every live process has reported its status (at most ``wait`` s), then
        send a Resume naming every latch they report; return those ids (nothing sent when there
        are none). An e-stop that arrives after this look is not named, so it stays in force."""
        station = self.station
        start = time.time_ns()

        def heard_everyone() -> bool:
            alive = station.alive_robots()
            heard = {r for r, v in station.robots.items() if v.status_ns >= start}
            return bool(alive) and set(alive) <= heard

        self.wait(heard_everyone, wait)
        ids = tuple(sorted(self.latches()))
        if ids:
            self.resume(ids, reason)
        return ids

    def still_latched(self, ids: tuple[int, ...]) -> dict[int, list[str]]:
        """Which of ``ids`` live processes still report in their last status (id -> ids)."""
        wanted = set(ids)
        return {i: rids for i, rids in self.latches().items() if i in wanted}

    def confirm_resumed(self, ids: tuple[int, ...], wait: float) -> dict[int, list[str]]:
        """After a Resume of ``ids``: wait (at most ``wait`` s) until no live process reports any
        of them; return those still reported then (empty: every one cleared). A robot that did
        not take the Resume shows here, so a tool never says a fleet resumed that did not."""
        self.wait(lambda: not self.still_latched(ids), wait)
        return self.still_latched(ids)

    def confirm_stopped(self, msg: EStop, wait: float) -> tuple[list[str], list[str]]:
        """After :meth:`estop`: send ``msg`` again every :data:`RESEND` s until every live
        process reports its latch (listening :data:`ESTOP_SETTLE` s at least, ``wait`` s at
        most). Returns the live processes that still do not (none alive is no confirmation:
        ``["no live process"]``), and apart the ids two senders claim, whose own process this
        station cannot tell from the other (sent to for the whole ``wait``, never confirmed).

        A peer-mode session reaches another peer only once it has connected to it, which a
        one-shot tool has often not done when it first sends: a send then reaches the peers it
        connected to and not the others, and nothing else would ever tell those. A later send
        reaches them; the same id is the same latch, so a repeat changes nothing where it held.
        """
        station = self.station
        start = time.monotonic()
        give_up, resend = start + wait, start + RESEND

        def missing() -> tuple[list[str], list[str]]:
            rows, left, contested = station.robots, [], []
            for rid in sorted(station.alive_robots()):
                v = rows.get(rid)
                if v is not None and v.contested:
                    contested.append(rid)
                elif v is None or v.status is None or msg.estop_id not in v.status.latches:
                    left.append(rid)
            return left, contested

        while True:
            station.poll()
            left, contested = missing()
            now = time.monotonic()
            done = not left and not contested and now - start >= ESTOP_SETTLE
            if done and station.alive_robots():
                return [], []
            if now > give_up:
                return (left or ([] if contested else ["no live process"])), contested
            if now >= resend:
                self._put(msg)
                resend = now + RESEND
            self.bus.wakeup.wait(0.05)
            self.bus.wakeup.clear()

    def seen(self, now_ns: int | None = None) -> str:
        """One line of what this client has heard: the live processes, each one's last state
        and how long ago it arrived (on this machine's clock), and what its bus refused."""
        self.station.poll()
        rows = self.status_table(now_ns)
        parts = []
        for r in rows:
            age = "no status" if r["age_s"] is None else f"{r['age_s']:.1f} s ago"
            live = "" if r["alive"] else ", token gone"
            parts.append(f"{printable(r['id'])} {r['state']} ({age}{live})")
        refused = self.bus.rejected()
        out = "; ".join(parts) or "no process of this fleet"
        if refused:
            out += "; refused " + ", ".join(f"{k} x{v}" for k, v in sorted(refused.items()))
        return out

    # -- what the fleet says --------------------------------------------------------------------
    def status_table(self, now_ns: int | None = None) -> list[dict[str, Any]]:
        """One row per process the station knows: its last status, how old it is, and the state
        to show: ``lost`` when its liveliness token is gone, ``conflict`` when two senders claim
        its role and which holds the token cannot be told (see
        :meth:`GroundStation.agent_conflict`), ``stale`` when its last status is older than
        :data:`STALE_AFTER` s, else the state it reported (``-`` before any)."""
        station = self.station
        now = time.time_ns() if now_ns is None else now_ns
        alive = station.alive_robots()
        heard = {k for k, v in station.robots.items() if v.status is not None}
        # Bounded like the station's table: a flood of made-up tokens cannot crowd out a robot
        # whose agent has spoken.
        silent = sorted(set(alive) - heard)[: max(0, station.robots.maxlen - len(heard))]
        ids = sorted(heard | set(silent))
        rows: list[dict[str, Any]] = []
        for rid in ids:
            view = station.robots.get(rid)
            s = view.status if view is not None else None
            age = None if s is None or view is None else max(0.0, (now - view.status_ns) / 1e9)
            if rid not in alive and s is not None:
                shown = "lost"
            elif view is not None and view.contested:
                # Two senders claim the robot's role and this station cannot tell which holds
                # its token: neither one's state is shown as the robot's.
                shown = "conflict"
            elif age is not None and age > STALE_AFTER:
                shown = "stale"
            else:
                shown = s.state if s is not None else "-"
            rows.append(
                {
                    "id": rid,
                    "role": s.role if s else "/".join(sorted(alive.get(rid, ()))) or "?",
                    "alive": rid in alive,
                    "state": shown,
                    "reported_state": s.state if s else None,
                    "age_s": None if age is None else round(age, 3),
                    "follows": s.follows if s else None,
                    "tracking_error_m": s.tracking_error if s else None,
                    "detail": (
                        station.agent_conflict(rid, settle=False)
                        if shown == "conflict"
                        else (s.detail if s else "")
                    ),
                    "latches": list(s.latches) if s else [],
                    "rejected": dict(s.rejected) if s else {},
                }
            )
        return rows
