"""The one code path from received frames to gated outputs, shared by live, replay and HIL.

    frames --update--> InputParser --snapshot--> TickInputs --Controller.step--> TickOutputs
           --OutputGate.apply--> gated TickOutputs --OutputPacker--> CCU_1/2/3 payloads
           |------------ sample ------------|  |-------------- control --------------|

Pure: time is passed in, nothing here touches a bus, a clock or a file. The
service adds the python-can transport and the fixed-step schedule around it;
replay feeds it frames from a log on the log's own timeline.
"""

from __future__ import annotations

from clutchd.bus.dbcmap import Plan
from clutchd.bus.packer import OutputPacker
from clutchd.bus.parser import InputParser, ValidityParams
from clutchd.core.controller import Controller, ControllerParams
from clutchd.core.gate import OutputGate
from clutchd.core.learned import LearnedState
from clutchd.core.types import TickInputs, TickOutputs


class Pipeline:
    def __init__(self, plan: Plan, validity: ValidityParams, control: ControllerParams,
                 dt_s: float, learned: LearnedState | None = None):
        self.parser = InputParser(plan, validity)
        self.controller = Controller(control, dt_s, learned)
        self.gate = OutputGate(control.gate, dt_s)
        self.packer = OutputPacker(plan)
        self.inputs = TickInputs()

    def update(self, t_s: float, arbitration_id: int, data: bytes) -> None:
        """A received frame into the latest-value store (never raises)."""
        self.parser.update(t_s, arbitration_id, data)

    def step(self, t_s: float, command_delivered: bool = True) -> TickOutputs:
        """One tick at ``t_s``: snapshot, control, gate. Returns the (reused) outputs.

        ``inputs.applied_target_pressure_bar``, the target pressure that really drove
        the clutch when it was not clutchd's own, is NaN (clutchd's own command acts)
        unless the plan routes a frame into it: replay of a log with CCU_1 frames.
        ``command_delivered``: the previous tick's command reached the bus (live: the
        send result; replay has no bus to fail, and a logged command that goes missing is
        the Controller's to notice).
        """
        self.sample(t_s, command_delivered)
        return self.control()

    def sample(self, t_s: float, command_delivered: bool = True) -> TickInputs:
        """The first half of ``step``: the parser's snapshot into ``inputs`` (reused)."""
        inputs = self.inputs
        self.parser.snapshot(t_s, inputs)
        inputs.command_delivered = command_delivered
        return inputs

    def control(self) -> TickOutputs:
        """The second half of ``step``: control and gate on ``inputs`` as they stand (replay
        may run it in another process than ``sample``, on the inputs it sampled)."""
        return self.gate.apply(self.controller.step(self.inputs))

    def learned_state(self) -> LearnedState:
        return self.controller.learned_state()
