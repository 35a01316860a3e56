"""Rate limits of the daemon: a token bucket per connection and machine, and a reject log that does not flood."""

from __future__ import annotations


class TokenBucket:
    """``rate`` tokens per second up to ``burst``; rate 0 means unlimited."""

    __slots__ = ("rate", "burst", "tokens", "t")

    def __init__(self, rate: float, burst: float, now: float):
        self.rate = float(rate)
        self.burst = max(float(burst), 1.0)
        self.tokens = self.burst
        self.t = now

    def take(self, now: float) -> bool:
        if self.rate <= 0:
            return True
        tok = self.tokens + (now - self.t) * self.rate
        self.t = now
        if tok > self.burst:
            tok = self.burst
        if tok >= 1.0:
            self.tokens = tok - 1.0
            return True
        self.tokens = tok
        return False


class RejectLog:
    """Rate-limited log lines for rejects: ``burst`` lines per reason per ``interval_s``;
    the rest are counted and summarised in one line when the window closes."""

    def __init__(self, logger, interval_s: float, burst: int):
        self.log = logger
        self.interval = float(interval_s)
        self.burst = int(burst)
        self.win: dict[str, list] = {}  # reason -> [window start, lines logged, suppressed]

    def __call__(self, reason: str, origin: str, detail: str, now: float) -> None:
        w = self.win.get(reason)
        if w is None or now - w[0] >= self.interval:
            if w is not None and w[2]:
                self.log.warning("rejected %d more inputs (%s) in the last %.0f s", w[2], reason, now - w[0])
            w = self.win[reason] = [now, 0, 0]
        if w[1] < self.burst:
            w[1] += 1
            self.log.warning("rejected input (%s) from %s: %s", reason, origin, detail)
        else:
            w[2] += 1

    def tick(self, now: float) -> None:
        for reason, w in list(self.win.items()):
            if now - w[0] >= self.interval:
                if w[2]:
                    self.log.warning("rejected %d more inputs (%s) in the last %.0f s", w[2], reason, now - w[0])
                del self.win[reason]
