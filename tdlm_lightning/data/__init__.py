"""The fixed boundaries S_0, S_L: two-digit MNIST (`mnist`), random patterns and a teacher
network (`scenarios`), and their datamodules."""

from tdlm_lightning.data.mnist import BinaryMnist, MnistFileError, TdlmDataModule, load_binary_mnist
from tdlm_lightning.data.scenarios import Boundaries, ScenarioDataModule, load_scenario

__all__ = ["BinaryMnist", "Boundaries", "MnistFileError", "ScenarioDataModule", "TdlmDataModule", "load_binary_mnist",
           "load_scenario"]
