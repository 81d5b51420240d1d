"""FEPC: EPC with fiber-length and fiber-velocity feedback, like a stretch reflex (DESIGN §3).

For each muscle i, with l̃ = lM/L0 and ṽ the fiber velocity in Vmax·L0 (lengthening > 0):

    u_i = clip(a_i* + k_l·(l̃_i − l̃_i*) + k_v·ṽ_i, 0.01, 1)

l̃_i* is the fiber length the EPC predictor finds at the target, so at rest on the target the
output equals EPC's; a stretched or lengthening muscle is excited more.
"""

from __future__ import annotations

from .epc import EpcController
from .gsc import GscMixin, clip_activation


class FepcController(EpcController):
    name = "fepc"
    groups = ("activation", "model_error", "fepc")
    summary = "EPC + fiber-length and fiber-velocity feedback on both muscles"

    def reset(self, values, model_path=None):
        super().reset(values, model_path)
        self.k_l = values["fepc.k_l"]
        self.k_v = values["fepc.k_v"]
        self.length_ref = self.eq.fiber_length_norm
        self.reflex = (0.0, 0.0)

    def set_target(self, target_deg):
        super().set_target(target_deg)
        self.length_ref = self.eq.fiber_length_norm

    def feedback(self, snap) -> tuple[float, float]:
        """FEPC's (flexor, extensor) additions to the feedforward, from the measured fibers."""
        ln, vn, ref = snap.fiber_length_norm, snap.fiber_velocity_norm, self.length_ref
        self.reflex = (
            self.k_l * (ln[0] - ref[0]) + self.k_v * vn[0],
            self.k_l * (ln[1] - ref[1]) + self.k_v * vn[1],
        )
        return self.reflex

    def compute(self, snap):
        fb = self.feedback(snap)
        return clip_activation(self.feedforward[0] + fb[0]), clip_activation(self.feedforward[1] + fb[1])

    def signals(self):
        return {**super().signals(), "reflex.flexor": self.reflex[0], "reflex.extensor": self.reflex[1]}


class FepcGscController(GscMixin, FepcController):
    """FEPC and the gated GSC at the same time (the paper reports this coupling unstable; on our
    plants it settles, see static/help.md)."""

    name = "fepc-gsc"
    groups = ("activation", "model_error", "fepc", "gsc")
    summary = "FEPC and GSC at once (the paper calls it unstable)"

    def compute(self, snap):
        e, e_dot, dt = self.observe(snap)
        fb = self.feedback(snap)
        u_f = self.feedforward[0] + fb[0] + self.pid.update(e, e_dot, dt)
        return clip_activation(u_f), clip_activation(self.feedforward[1] + fb[1])
