"""Warnings while a fit runs, so that a user is never left with a silently bad grid.

:class:`Watch` follows the training loss and the held-out evaluations of ``torchvol fit`` and
says, once each, when

* the training loss has risen for long: its moving average (``SMOOTHING``) has stayed above
  ``RISE`` times its lowest value at the current level, and not fallen to ``RECOVERY`` of its
  highest value in the last ``PATIENCE`` of the fit's steps (at least ``MIN_PATIENCE``), for that
  many steps —
  a fit diverging, or stuck after a bad step. A bump that the fit is recovering from is not
  one, and a finer level is judged only after its first window of steps: its first steps
  often raise the loss several-fold for a while;
* a held-out PSNR falls more than ``HELDOUT_DROP`` dB below the best one so far;
* the final grid is no better than an empty one on the held-out views.

It only warns: nothing is chosen on the held-out views. The warnings go to the log and to
``metrics.json``; the watch's state is in the checkpoint, so a resumed fit warns as one that
was never stopped.
"""
import math
from dataclasses import asdict, dataclass, field
from typing import Dict, List, Optional

__all__ = ["Watch"]

#: Weight of the newest loss in the moving average.
SMOOTHING = 0.02
#: The moving average above this times its lowest value counts as rising.
RISE = 2.0
#: Rising for this share of the fit's steps (at least MIN_PATIENCE) is a warning; it is also the window
#: from whose highest moving average a recovering loss has fallen to RECOVERY of it.
PATIENCE = 0.1
MIN_PATIENCE = 50
RECOVERY = 0.9
#: A held-out PSNR this many dB below the best one so far is a warning.
HELDOUT_DROP = 3.0


@dataclass
class Watch:
    """The state of the warnings of a fit of ``steps`` steps (all of it in :meth:`to_dict`)."""

    steps: int
    average: Optional[float] = None
    lowest: float = math.inf
    lowest_step: int = 0
    rising: int = 0
    level: int = 0
    judged_from: int = 0  #: the step from which the current level's loss is judged
    recent: List[float] = field(default_factory=list)  #: the moving average over the last window
    said: List[str] = field(default_factory=list)  #: the kinds already warned about
    warnings: List[Dict[str, object]] = field(default_factory=list)  #: ``{"step", "kind", "message"}``

    def _say(self, step: int, kind: str, message: str) -> Optional[str]:
        if kind in self.said:
            return None
        self.said.append(kind)
        self.warnings.append({"step": step, "kind": kind, "message": message})
        return message

    def loss(self, step: int, value: float, level: int = 0) -> Optional[str]:
        """Take the training loss of ``step`` at ``level``; returns a new warning, if any."""
        if not math.isfinite(value):
            return None
        window = max(MIN_PATIENCE, int(PATIENCE * self.steps))
        if level != self.level:
            self.level, self.lowest, self.rising, self.recent = level, math.inf, 0, []
            self.judged_from = step + window
        self.average = value if self.average is None else (1 - SMOOTHING) * self.average + SMOOTHING * value
        if step < self.judged_from:
            return None
        if self.average < self.lowest:
            self.lowest, self.lowest_step = self.average, step
        self.recent.append(self.average)
        if len(self.recent) > window:
            del self.recent[0]
        recovering = self.average < RECOVERY * max(self.recent)  # down from the window's peak
        self.rising = self.rising + 1 if self.average > RISE * self.lowest and not recovering else 0
        if self.rising >= window:
            return self._say(step, "loss_rising",
                             f"the training loss has risen for {self.rising} steps, to {self.average:.3g} from "
                             f"{self.lowest:.3g} at step {self.lowest_step}: the fit may be diverging "
                             "(a smaller --lr, or more --tv-weight, may help)")
        return None

    def heldout(self, step: int, evaluations: List[Dict[str, object]]) -> Optional[str]:
        """Take the evaluations so far (the last one new); returns a new warning, if any."""
        values = [e["psnr"] for e in evaluations if isinstance(e.get("psnr"), (int, float))]
        if len(values) < 2:
            return None
        best = max(values[:-1])
        if values[-1] < best - HELDOUT_DROP:
            return self._say(step, "heldout_falling",
                             f"the held-out PSNR fell to {values[-1]:.2f} dB at step {step}, "
                             f"{best - values[-1]:.1f} dB below its best ({best:.2f} dB)")
        return None

    def final(self, step: int, psnr: Optional[float], empty_psnr: Optional[float]) -> Optional[str]:
        """Compare the final held-out PSNR with an empty grid's; returns a new warning, if any."""
        if psnr is None or empty_psnr is None or psnr > empty_psnr:
            return None
        return self._say(step, "worse_than_empty",
                         f"the fitted grid scores {psnr:.2f} dB on the held-out views, no better than an empty "
                         f"grid ({empty_psnr:.2f} dB): the fit failed (a smaller --lr may help)")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, value: dict) -> "Watch":
        return cls(**value)
