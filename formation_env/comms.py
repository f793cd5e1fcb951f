"""The communication model of the world: delays, packet loss and range-limited links.

A :class:`CommsModel` (the scenario's ``[comms]`` table, off by default) says how messages cross the
links of the communication graph: every link ``i ← j`` (``a_ij > 0``) and every leader link
``i ← L`` (``b_i > 0``). Each control step every sender posts one message; on each link it is

1. **out of range** (with ``range``: sender and receiver further apart than ``range`` metres when it
   is posted) and so never delivered; otherwise
2. **lost**, with probability ``loss_rate`` (``loss = "bernoulli"``), or by a two-state
   Gilbert–Elliott chain per link (``loss = "gilbert_elliott"``: in the good state a message is lost
   with probability ``loss_good``, in the bad one with ``loss_bad``; the chain enters the bad state
   with probability ``burst_enter`` and leaves it with ``burst_exit`` per step); otherwise
3. **delivered** ``delay`` steps later, plus a random ``0 … delay_jitter`` steps drawn per message.

A receiver holds, per link, the newest message delivered so far (a late, older message does not
replace a newer one) and its **age** (steps since it was posted); with ``max_age`` a held message
older than ``max_age`` seconds is forgotten. :class:`LinkState` is the one realisation of all this:
the env owns it, builds the neighbour and leader blocks of the observations from the held messages,
and reports the deliveries in the infos; the controllers' :class:`~controllers.channel.MessageChannel`
follows the same deliveries through the message ages of the observation.

All draws come from one ``numpy.random.Generator`` per episode (the env's), in a fixed order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .numbers import check_choice, check_int, check_range, check_real

__all__ = ["LOSS_MODELS", "CommsModel", "LinkState"]

LOSS_MODELS: tuple[str, ...] = ("none", "bernoulli", "gilbert_elliott")


@dataclass(frozen=True)
class CommsModel:
    """How messages cross the links (module docstring); the defaults deliver every message at once.

    Attributes
    ----------
    delay : fixed delay of every message [steps]
    delay_jitter : extra delay drawn per message, uniform on ``0 … delay_jitter`` [steps]
    loss : ``"none"``, ``"bernoulli"`` or ``"gilbert_elliott"``
    loss_rate : probability that a message is lost (``"bernoulli"``)
    burst_enter, burst_exit : per-step probabilities of entering and leaving the bad state
        (``"gilbert_elliott"``)
    loss_good, loss_bad : loss probabilities in the good and the bad state (``"gilbert_elliott"``)
    range : links exist only between robots (and between the leader and a pinned robot) closer than
        this [m]; None: everywhere
    max_age : a held message older than this [s] is forgotten; None: kept until a newer one arrives
    leader : whether the leader's broadcast crosses the model too (False: pinned robots always hear it)
    """

    delay: int = 0
    delay_jitter: int = 0
    loss: str = "none"
    loss_rate: float = 0.0
    burst_enter: float = 0.0
    burst_exit: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0
    range: float | None = None
    max_age: float | None = None
    leader: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("delay", "delay_jitter"):
            set_(self, name, check_int("comms", name, getattr(self, name), 0))
        check_choice("comms", "loss", self.loss, LOSS_MODELS)
        for name in ("loss_rate", "burst_enter", "loss_good", "loss_bad"):
            set_(self, name, check_range("comms", name, getattr(self, name), 0.0, 1.0))
        set_(self, "burst_exit", check_range("comms", "burst_exit", self.burst_exit, 0.0, 1.0, low_open=True))
        for name in ("range", "max_age"):
            if getattr(self, name) is not None:
                set_(self, name, check_real("comms", name, getattr(self, name), positive=True))
        if not isinstance(self.leader, bool):
            raise ValueError(f"comms.leader must be true or false, got {self.leader!r}")
        if self.loss != "bernoulli" and self.loss_rate:
            raise ValueError(f"comms.loss_rate = {self.loss_rate} is used only with loss = 'bernoulli', "
                             f"not {self.loss!r}")
        if self.loss != "gilbert_elliott":
            default = CommsModel.__dataclass_fields__
            unused = [k for k in ("burst_enter", "burst_exit", "loss_good", "loss_bad")
                      if getattr(self, k) != default[k].default]
            if unused:
                raise ValueError(f"comms.{unused[0]} = {getattr(self, unused[0])} is used only with "
                                 f"loss = 'gilbert_elliott', not {self.loss!r}")

    @property
    def max_delay(self) -> int:
        """Longest delay of a message [steps]."""
        return self.delay + self.delay_jitter

    @property
    def mean_loss(self) -> float:
        """Long-run fraction of in-range messages lost (the Gilbert–Elliott chain's stationary mix)."""
        if self.loss == "bernoulli":
            return self.loss_rate
        if self.loss == "gilbert_elliott":
            bad = self.burst_enter / (self.burst_enter + self.burst_exit)
            return (1.0 - bad) * self.loss_good + bad * self.loss_bad
        return 0.0


class LinkState:
    """One episode's realisation of a :class:`CommsModel` on a fixed set of links.

    Parameters
    ----------
    model : the communication model
    receivers, senders : (L,) the robot that receives each link and the row of ``payload`` (the
        sender) that it carries
    width : columns of one message
    dt : control step [s] (for ``max_age``)
    always : (L,) links that bypass the model (delivered at once, always)

    Each :meth:`step` takes the messages every sender posts now ``payload`` (S, w) and the senders' and
    receivers' positions, and updates :attr:`held` (L, w), :attr:`has` (L,) and :attr:`age` (L,) [steps],
    :attr:`delivered` and :attr:`dropped` (L,) of this step, and :attr:`in_range` (L,).
    """

    def __init__(self, model: CommsModel, receivers: np.ndarray, senders: np.ndarray, width: int, dt: float,
                 always: np.ndarray | None = None) -> None:
        self.model = model
        self.receivers = np.asarray(receivers, dtype=np.intp)
        self.senders = np.asarray(senders, dtype=np.intp)
        self.L = self.receivers.size
        self.width = width
        self.dt = float(dt)
        self.always = np.zeros(self.L, dtype=bool) if always is None else np.asarray(always, dtype=bool)
        self._window = model.max_delay + 1
        self._max_age = None if model.max_age is None else int(np.floor(model.max_age / self.dt + 1e-9))
        if self._max_age is not None and self._max_age < model.delay:
            raise ValueError(f"comms.max_age = {model.max_age:g} s is shorter than the delay of {model.delay} steps "
                             f"({model.delay * self.dt:g} s): every message would be forgotten as it arrives")
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        """Start an episode: nothing held, nothing pending, every Gilbert–Elliott chain in the good state."""
        self.rng = rng
        L, w = self.L, self._window
        self.k = -1
        self.held = np.zeros((L, self.width))
        self.has = np.zeros(L, dtype=bool)
        self.posted = np.full(L, -1, dtype=np.int64)  # post step of the held message
        self.age = np.zeros(L, dtype=np.int64)
        self._pending = np.full((w, L), -1, dtype=np.int64)  # post step arriving at step (slot mod w)
        self._ring = None  # the payloads of the last w steps, (w, S, width)
        self.bad = np.zeros(L, dtype=bool)
        self.delivered = np.zeros(L, dtype=bool)
        self.dropped = np.zeros(L, dtype=bool)
        self.in_range = np.ones(L, dtype=bool)
        self.counts = {"posted": 0, "delivered": 0, "lost": 0, "out_of_range": 0}

    def step(self, payload: np.ndarray, sender_pos: np.ndarray, receiver_pos: np.ndarray) -> None:
        """Post this step's messages (S, width) and deliver what arrives now.

        ``sender_pos`` (S, 2) and ``receiver_pos`` (n, 2) are the true positions [m] (for ``range``).
        """
        m, L = self.model, self.L
        self.k += 1
        k, w = self.k, self._window
        if self._ring is None:
            self._ring = np.zeros((w, *payload.shape))
        self._ring[k % w] = payload
        rng = self.rng
        # 1. range (at posting)
        if m.range is not None:
            gap = sender_pos[self.senders] - receiver_pos[self.receivers]
            self.in_range = (np.square(gap).sum(axis=1) <= m.range * m.range) | self.always
        # 2. loss
        if m.loss == "bernoulli":
            lost = rng.random(L) < m.loss_rate
        elif m.loss == "gilbert_elliott":
            flip = rng.random(L)
            self.bad = np.where(self.bad, flip >= m.burst_exit, flip < m.burst_enter)
            lost = rng.random(L) < np.where(self.bad, m.loss_bad, m.loss_good)
        else:
            lost = np.zeros(L, dtype=bool)
        lost &= ~self.always
        lost &= self.in_range
        sent = self.in_range & ~lost
        # 3. delay
        delay = np.full(L, m.delay, dtype=np.int64)
        if m.delay_jitter:
            delay += rng.integers(0, m.delay_jitter + 1, size=L)
        delay[self.always] = 0
        rows = np.flatnonzero(sent)
        slots = (k + delay[rows]) % w
        self._pending[slots, rows] = np.maximum(self._pending[slots, rows], k)
        # deliveries now: the newest message arriving at step k, if newer than the held one
        arriving = self._pending[k % w].copy()
        self._pending[k % w] = -1
        newer = arriving > self.posted
        self.delivered = newer
        if newer.any():
            idx = np.flatnonzero(newer)
            post = arriving[idx]
            self.held[idx] = self._ring[post % w, self.senders[idx]]
            self.posted[idx] = post
            self.has[idx] = True
        self.age = np.where(self.has, k - self.posted, 0)
        if self._max_age is not None:
            stale = self.has & (self.age > self._max_age)
            self.has &= ~stale
            self.posted[stale] = -1
            self.age[stale] = 0
            self.delivered &= self.has  # a message older than max_age on arrival (jitter) is not kept
        self.dropped = ~sent
        c = self.counts
        c["posted"] += L
        c["delivered"] += int(sent.sum())
        c["lost"] += int(lost.sum())
        c["out_of_range"] += int((~self.in_range).sum())
