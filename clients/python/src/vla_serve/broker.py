"""An action broker for a robot served over a network: it executes the current chunk at
the control rate while the next one is computed, tells the server how many actions of
the current chunk were executed (real-time chunking), and takes the new chunk up at the
action the robot has reached when it arrives."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Callable, Mapping, Optional, Sequence

import numpy as np

from .client import ActResult, PolicyClient

#: What the robot sees now: (images by camera, state, prompt).
Observe = Callable[[], tuple[Mapping[str, np.ndarray], Optional[Sequence[float]], str]]


@dataclasses.dataclass
class Switch:
    """One chunk taken over from the previous one."""

    #: actions of the previous chunk executed when the observation was taken
    executed: int
    #: actions executed from the previous chunk while the call ran
    meanwhile: int
    #: what the server reported (``status``, ``boundary_jump``, ...)
    rtc: Optional[dict]


class ActionBroker:
    """Hands out one action per control tick.

    >>> broker = ActionBroker(client, hz=50)
    >>> while running:
    ...     robot.apply(broker.action(observe))   # paced at 50 Hz

    The first call waits for a cold chunk. After that, once ``replan_every`` actions of
    the current chunk are done (default half the horizon), the next observation is taken
    and sent in the background with ``rtc {executed, hz}``; the robot keeps executing the
    current chunk meanwhile, and when the answer comes it continues with the new chunk at
    the index it reached (the new chunk's action i stands for the old one's executed + i).
    A chunk that runs out before the next arrives makes ``action`` wait for it
    (``starved`` counts those). ``guidance=False`` asks the server to measure the jump at
    each switch without pulling the new chunk toward the old one. ``clock`` and ``sleep``
    pace the ticks (the monotonic clock by default; a simulator passes its own time).
    """

    def __init__(
        self,
        client: PolicyClient,
        hz: float,
        replan_every: Optional[int] = None,
        guidance: bool = True,
        session: Optional[str] = None,
        sampler: Optional[str] = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (hz > 0 and np.isfinite(hz)):
            raise ValueError(f"hz must be positive, got {hz}")
        self.client = client
        self.hz = float(hz)
        self.replan_every = replan_every
        self.guidance = guidance
        self.session = session or client.session
        self.sampler = sampler
        self._clock = clock
        self._sleep = sleep
        #: every chunk taken over, oldest first
        self.switches: list[Switch] = []
        self.starved = 0
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
        self._chunk: Optional[ActResult] = None
        self._index = 0
        self._pending: Optional[tuple[concurrent.futures.Future, int, int]] = None
        self._next_tick: Optional[float] = None

    def _request(self, seen, rtc: dict) -> ActResult:
        images, state, prompt = seen
        return self.client.act(images, state, prompt, session=self.session, sampler=self.sampler, rtc=rtc)

    def _take_over(self, result: ActResult, executed: int, sent_index: int) -> None:
        meanwhile = self._index - sent_index
        self.switches.append(Switch(executed=executed, meanwhile=meanwhile, rtc=result.rtc))
        self._chunk = result
        self._index = min(meanwhile, len(result.actions) - 1)

    def action(self, observe: Observe) -> np.ndarray:
        """The action for this control tick (it sleeps until the tick)."""
        now = self._clock()
        if self._next_tick is not None and self._next_tick > now:
            self._sleep(self._next_tick - now)
        if self._chunk is None:
            self._chunk = self._request(observe(), {"hz": self.hz, "guidance": self.guidance})
            self._index = 0
        if self._pending is not None:
            future, executed, sent_index = self._pending
            ran_out = self._index >= len(self._chunk.actions)
            if ran_out and not future.done():
                self.starved += 1
            if future.done() or ran_out:
                self._pending = None
                self._take_over(future.result(), executed, sent_index)
        chunk = self._chunk
        every = self.replan_every or max(1, len(chunk.actions) // 2)
        if self._pending is None and self._index >= every:
            rtc = {"executed": self._index, "hz": self.hz, "guidance": self.guidance}
            # The observation is taken here, on the robot's thread; only the call runs in
            # the background.
            future = self._pool.submit(self._request, observe(), rtc)
            self._pending = (future, self._index, self._index)
        action = chunk.actions[min(self._index, len(chunk.actions) - 1)]
        self._index += 1
        tick = 1.0 / self.hz
        self._next_tick = max(self._next_tick or 0.0, self._clock() - tick) + tick
        return action

    def close(self) -> None:
        self._pool.shutdown(wait=True)

    def __enter__(self) -> "ActionBroker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
