"""Fixed excitations: the open-loop baseline and the static-balance check."""

from __future__ import annotations

from .base import Controller


class ConstantController(Controller):
    name = "constant"
    groups = ("constant",)
    summary = "holds the excitations constant.flexor and constant.extensor"

    def reset(self, values, model_path=None):
        self.u = (values["constant.flexor"], values["constant.extensor"])

    def compute(self, snap):
        return self.u
