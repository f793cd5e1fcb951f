"""The communication channel between robot controllers: the only way robot data crosses robots.

Each control step is synchronous (fidelity §4 step 1, a Jacobi update): every robot posts one
:class:`Message` (its current position and offset, and the virtual velocity it computed at the
previous step), then :meth:`MessageChannel.exchange` freezes the posted messages into one snapshot,
and each robot reads from it only the messages of its in-neighbours in A (``a_ij > 0``: i receives j).

In a world with a communication model (:mod:`formation_env.comms`) the env decides which message of
each link arrives; :meth:`MessageChannel.exchange` then takes each link's message age from the
observations (``deliveries``) and hands each receiver the message its in-neighbour posted that many
steps before (or none), the same message whose contents the env put in the neighbour slot.
"""

from __future__ import annotations

from collections import deque
from types import MappingProxyType
from typing import Any, Mapping, NamedTuple

import numpy as np

from formation_env.graph import as_csr

__all__ = ["Message", "MessageChannel"]


class Message(NamedTuple):
    """What robot ``sender`` tells its out-neighbours at control step ``step`` (immutable; a named
    tuple: built every step for every robot, ≈ 3× cheaper than a frozen dataclass).

    Attributes
    ----------
    sender : index of the sending robot
    step : control step at which it was posted
    position : (2,) position of the sender's point C at this step [m]
    offset : (2,) the sender's formation offset Δ_j [m]
    velocity : (2,) the sender's broadcast (virtual) velocity Ṗ̃_j from the previous step [m/s]
    leader : the sender's estimate ``(x, y, ẋ, ẏ)`` of the leader from the previous step and the hops
        it travelled, ``(hops, estimate)`` (:mod:`controllers.leader`); None: none (or no relay)
    """

    sender: int
    step: int
    position: tuple[float, float]
    offset: tuple[float, float]
    velocity: tuple[float, float]
    leader: tuple[int, tuple[float, float, float, float]] | None = None

    @classmethod
    def make(cls, sender: int, step: int, position: Any, offset: Any, velocity: Any) -> "Message":
        """A message from array-likes (converted to float tuples)."""
        def pair(v: Any) -> tuple[float, float]:
            a = np.asarray(v, dtype=float).reshape(2)
            return float(a[0]), float(a[1])
        return cls(int(sender), int(step), pair(position), pair(offset), pair(velocity))


class MessageChannel:
    """Synchronous message exchange following the communication graph.

    Parameters
    ----------
    adjacency : (n, n) weights, dense or scipy sparse; ``a_ij > 0``: robot i receives robot j
    memory : snapshots kept for delayed deliveries: the longest delay [steps] + 1
    """

    def __init__(self, adjacency: Any, memory: int = 1) -> None:
        a = as_csr(adjacency)
        self.n = a.shape[0]
        self._in = tuple(tuple(int(j) for j in a.indices[a.indptr[i]:a.indptr[i + 1]]) for i in range(self.n))
        if isinstance(memory, bool) or not isinstance(memory, int) or memory < 1:
            raise ValueError(f"MessageChannel memory must be a positive integer, got {memory!r}")
        self.memory = memory
        self.reset()

    def in_neighbours(self, receiver: int) -> tuple[int, ...]:
        """Indices j with ``a_ij > 0`` (robots whose messages ``receiver`` gets), ascending."""
        return self._in[receiver]

    def reset(self) -> None:
        """Forget all messages (start of an episode)."""
        self._outbox: dict[int, Message] = {}
        self._snapshot: Mapping[int, Message] = MappingProxyType({})
        self._history: deque[Mapping[int, Message]] = deque(maxlen=self.memory)
        self._held: dict[int, dict[int, Message]] | None = None
        self.step = 0

    def post(self, message: Message) -> None:
        """Queue ``message`` for the next :meth:`exchange` (one message per sender and step)."""
        if not 0 <= message.sender < self.n:
            raise ValueError(f"sender {message.sender} is not a robot of this channel (n = {self.n})")
        if message.sender in self._outbox:
            raise ValueError(f"robot_{message.sender} already posted a message for step {self.step}")
        self._outbox[message.sender] = message

    def exchange(self, deliveries: Any = None) -> None:
        """Deliver the posted messages (the synchronous snapshot) and advance the step.

        ``deliveries``: None delivers every message at once; else, per receiver i, a sequence over its
        in-neighbours (in :meth:`in_neighbours` order) of the age [steps] of the message it holds from
        each, or a negative number for none (the env's realisation, read from the observations). A
        message of age a is the one posted a steps ago; it must still be in memory or be the one held.
        """
        self._snapshot = MappingProxyType(dict(self._outbox))
        self._history.appendleft(self._snapshot)
        self._outbox = {}
        if deliveries is not None:
            held = self._held or [{} for _ in range(self.n)]
            new: list[dict[int, Message]] = []
            for i, ages in enumerate(deliveries):
                senders = self._in[i]
                if len(ages) != len(senders):
                    raise ValueError(f"deliveries of robot_{i} list {len(ages)} ages for its {len(senders)} "
                                     "in-neighbours")
                box = {}
                for j, age in zip(senders, ages):
                    if age < 0:
                        continue
                    age = int(age)
                    kept = held[i].get(j)
                    if kept is not None and kept.step == self.step - age:
                        box[j] = kept
                    elif age < len(self._history) and j in self._history[age]:
                        box[j] = self._history[age][j]
                    else:
                        raise ValueError(f"robot_{i} holds a message of robot_{j} from {age} steps ago, which the "
                                         f"channel no longer has (memory {self.memory} steps)")
                new.append(box)
            self._held = new
        else:
            self._held = None
        self.step += 1

    def inbox(self, receiver: int) -> dict[int, Message]:
        """The messages ``receiver`` holds from its in-neighbours now, keyed by sender."""
        if self._held is not None:
            return dict(self._held[receiver])
        return {j: self._snapshot[j] for j in self._in[receiver] if j in self._snapshot}
