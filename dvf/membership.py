"""Who is alive in a run, from its liveliness tokens: live instances per process, joins, leaves and restarts."""

from __future__ import annotations

from dataclasses import dataclass

from dvf import wire


@dataclass(frozen=True)
class Change:
    """One token that appeared or went: `alive/<role>/<ident>/<instance>`."""

    role: str
    ident: str
    instance: str
    joined: bool  # the token appeared (False: it went)
    new_instance: bool  # an instance of this process never seen before (a start or a restart)
    gone: bool  # no instance of this process is left

    @property
    def who(self) -> str:
        """The process's name in events: "role/ident"."""
        return f"{self.role}/{self.ident}"


class Membership:
    """Live instances of every process of a run (a restart is a new instance; a frozen one keeps its token)."""

    def __init__(self, keys: wire.Keys) -> None:
        self.keys = keys
        self.live: dict[str, set[str]] = {}  # "role/ident" -> live instances
        self._seen: dict[str, set[str]] = {}  # "role/ident" -> every instance ever seen

    def update(self, key: str, delete: bool) -> Change | None:
        """Apply one liveliness sample; None for a key that is not one of the run's tokens."""
        try:
            role, ident, inst = self.keys.parse_alive(key)
        except wire.WireError:
            return None
        who = f"{role}/{ident}"
        live, seen = self.live.setdefault(who, set()), self._seen.setdefault(who, set())
        new = not delete and inst not in seen
        if delete:
            live.discard(inst)
        else:
            live.add(inst)
            seen.add(inst)
        return Change(role, ident, inst, not delete, new, not live)

    def alive(self, who: str) -> bool:
        """Whether the process "role/ident" holds a token now."""
        return bool(self.live.get(who))

    def all_alive(self, whos) -> bool:
        """Whether every process of `whos` holds a token now."""
        return all(self.live.get(w) for w in whos)
