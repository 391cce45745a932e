"""The teacher-student overlaps R_l of a teacher scenario, on the clock of c, C, q, Q.

R_l = (1/(N_l N_{l-1})) sum J_l^student J_l^teacher for the weights of every layer l = 1..L
(quantity "R"), and its spin counterpart R^S_l = (1/(N M)) sum S_l^student S_l^teacher, against
the teacher's internal representations of the training inputs, for the hidden layers l = 1..L-1
(quantity "R_S"); layer 0 is the mean over layers. Rows have t_w = 0 and t the MD time; they are
measured at every step on which any two-time observable is (the log grid from t = 0 and the grid
after each waiting time). The teacher (a teacher scenario's `Boundaries.teacher`) is written to
`teacher.npz` in the run directory:

    J_in [N, N_0], J_mid [L-2, N, N], J_out [N_L, N]   the teacher's weights J_1..J_L
    S [L-1, N, M]                                      its hidden spins on the training inputs
"""

from __future__ import annotations

import io
from collections.abc import Mapping

import numpy as np
import torch

from tdlm_lightning.io.atomic import atomic_write
from tdlm_lightning.md.clock import EventClock
from tdlm_lightning.physics.observables import global_average, teacher_student_overlap
from tdlm_lightning.physics.state import TdlmState
from tdlm_lightning.simulation.reporter import SimulationView
from tdlm_lightning.simulation.reporters.clocked import ClockedReporter, waiting_time_grids
from tdlm_lightning.simulation.reporters.recorder import RunRecorder


class TeacherOverlapMonitor(ClockedReporter):
    """Measures R_l (weights, layers 1..L) and R^S_l (hidden spins, layers 1..L-1) against the
    teacher of the simulation's boundaries, which it writes to teacher.npz at its first report."""

    def __init__(self, recorder: RunRecorder, total_steps: int, points_per_decade: float,
                 waiting: Mapping[float, int]) -> None:
        """`waiting` maps each waiting time to its MD step (`RunSteps.waiting`), as for the correlations."""
        grids = waiting_time_grids(total_steps, points_per_decade, {0.0: 0, **waiting})
        super().__init__(EventClock(set().union(*(g.steps for g in grids.values()))))
        self.recorder = recorder
        self.teacher: TdlmState | None = None

    def report(self, view: SimulationView) -> None:
        if self.teacher is None:
            teacher = getattr(view.boundaries, "teacher", None)
            if teacher is None:
                raise ValueError("the teacher-student overlaps need a teacher scenario's data (data.kind=teacher)")
            self.teacher = TdlmState(*(t.to(view.images.device) for t in teacher))
            if view.shards.rank == 0:
                self._write_teacher()
        super().report(view)

    def _write_teacher(self) -> None:
        t = self.teacher
        arrays = {"J_in": t.J_in[0], "J_mid": t.J_mid[:, 0], "J_out": t.J_out[0], "S": t.S[:, 0]}
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **{k: v.cpu().numpy() for k, v in arrays.items()})
        atomic_write(self.recorder.run_dir.teacher, lambda f: f.write(buffer.getvalue()))

    @torch.no_grad()
    def measure(self, view: SimulationView) -> None:
        student, teacher = view.state, self.teacher
        for quantity, pairs in (("R", zip(student.weight_layers(), teacher.weight_layers())),
                                ("R_S", zip(student.spin_layers(), teacher.spin_layers()))):
            per_layer = [teacher_student_overlap(x.detach(), x_teacher) for x, x_teacher in pairs]
            layers = list(range(len(per_layer) + 1))
            values = torch.stack([global_average(per_layer), *per_layer], dim=1)
            tags = {l: f"{quantity}/{'global' if l == 0 else f'l{l:02d}'}" for l in layers}
            self.recorder.record_replicas(view, quantity, values, layers, tags)
