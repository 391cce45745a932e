"""The observers of a run as reporters (`simulation.reporter`): the recorder they write through,
the training monitor, the replica spawner, the correlations, the teacher-student overlaps and the
divergence guard; the end-of-run figures are `reporters.figures.RunFigures`."""

from tdlm_lightning.simulation.reporters.correlations import CorrelationMonitor
from tdlm_lightning.simulation.reporters.guard import DivergenceError, DivergenceGuard
from tdlm_lightning.simulation.reporters.recorder import RunRecorder
from tdlm_lightning.simulation.reporters.spawner import ReplicaSpawner
from tdlm_lightning.simulation.reporters.teacher_overlap import TeacherOverlapMonitor
from tdlm_lightning.simulation.reporters.training_monitor import TrainingMonitor

__all__ = ["CorrelationMonitor", "DivergenceError", "DivergenceGuard", "ReplicaSpawner", "RunRecorder",
           "TeacherOverlapMonitor", "TrainingMonitor"]
