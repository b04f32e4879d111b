"""Writing a controller: PD plus gravity compensation, u = G(q) − K_p e − K_d ė (N·m).

Importing this file registers the name "pd-gravity"; it is then usable wherever a
controller is named: ``[controller] name = "pd-gravity"`` in a scenario or campaign TOML,
``--controller pd-gravity`` on the CLI (once the module is imported, or declared by your
package in the entry-point group ``dsmc_pin.controllers``), ``make_controller("pd-gravity", arm)``.
Every array is (B, n): B scenarios of a batch (B = 1 for one run), n joints.
"""
from dataclasses import dataclass

from dsmc_pin.controllers import Controller, ControllerParams, StepOutput, gain, register_controller


@dataclass(frozen=True)
class PDGravityParams(ControllerParams):
    kp: float = gain(400.0, ">0")   # N·m/rad, validated, one value or one per joint
    kd: float = gain(60.0, ">0")    # N·m·s/rad


@register_controller
class PDGravity(Controller):
    name = "pd-gravity"
    Params = PDGravityParams

    def initial_state(self, q0, v0, period):    # per-run constants live in the state
        return self.params.kp, self.params.kd

    def step(self, state, t, q, v, ref):        # q, v and ref = (q_d, q̇_d, q̈_d): (B, n)
        kp, kd = state
        e, ed = q - ref[0], v - ref[1]
        return StepOutput(self.gravity(q) - kp * e - kd * ed, state, {"e": e})
