"""The paper's two segmented FEPC→GSC schemes (Fig. 12), which avoid running both at once.

Signal ``segment``: 0 while FEPC alone runs, 1 once the scheme has switched (it never switches
back until a new target). ``switch_time`` is when it switched (NaN before). After the switch the
PID acts as its gate (``gsc.gate_mode``) says; the gate watches the joint from the start of the
step, so a scheme that switched because the joint is still finds the gate open at once.
"""

from __future__ import annotations

import math

from .fepc import FepcController
from .gsc import GscMixin, StillDetector, clip_activation


class _Segmented(GscMixin, FepcController):
    groups = ("activation", "model_error", "fepc", "gsc", "scheme")

    def reset(self, values, model_path=None):
        super().reset(values, model_path)
        self.still = StillDetector(math.radians(values["scheme.still_deg_s"]), values["scheme.still_time_s"])
        self.segment = 0
        self.switch_time = math.nan

    def set_target(self, target_deg):
        """A new target is a new step: back to FEPC alone until the switch condition holds."""
        super().set_target(target_deg)
        self.pid.reset()  # the PID starts over with the new step
        self.still.rearm()
        self.segment = 0
        self.switch_time = math.nan

    def switch(self, snap) -> None:
        self.segment = 1
        self.switch_time = snap.time

    def signals(self):
        return {
            **super().signals(),
            "segment": float(self.segment),
            "switch_time": self.switch_time,
        }


class FepcFreezeGsc(_Segmented):
    """Scheme 1 (Fig. 12 red): FEPC until |e| < e_fix — or, if the error never gets there (a
    model error FEPC cannot remove), until the joint has been still — then the fiber length is
    frozen at its equilibrium value, the output returns to a*, and gated GSC corrects what is left."""

    name = "fepc-freeze-gsc"
    summary = "scheme 1: FEPC, then frozen length + GSC once |e| < scheme.e_fix_deg or the joint is still"

    def reset(self, values, model_path=None):
        super().reset(values, model_path)
        self.e_fix = math.radians(values["scheme.e_fix_deg"])

    def compute(self, snap):
        e, e_dot, dt = self.observe(snap)
        still = self.still.update(snap.velocity, snap.time)
        if self.segment == 0 and (abs(e) < self.e_fix or still):
            self.switch(snap)
        if self.segment == 0:
            return super().compute(snap)
        self.reflex = (0.0, 0.0)  # measured length replaced by the fixed final one
        a_star, a_ant = self.feedforward
        return clip_activation(a_star + self.pid.update(e, e_dot, dt)), a_ant


class FepcThenGsc(_Segmented):
    """Scheme 2 (Fig. 12 black): FEPC until the joint is still (|q̇| < still_deg_s for
    still_time_s, after it first moved), then gated GSC on top of the live FEPC."""

    name = "fepc-then-gsc"
    summary = "scheme 2: FEPC, plus GSC once the joint has been still"

    def compute(self, snap):
        e, e_dot, dt = self.observe(snap)
        still = self.still.update(snap.velocity, snap.time)
        if self.segment == 0 and still:
            self.switch(snap)
        fb = self.feedback(snap)
        u_f = self.feedforward[0] + fb[0]
        if self.segment == 1:
            u_f += self.pid.update(e, e_dot, dt)
        return clip_activation(u_f), clip_activation(self.feedforward[1] + fb[1])
