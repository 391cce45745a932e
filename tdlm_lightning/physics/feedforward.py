"""The feed-forward test networks of Appendix D, run with the TDLM's instantaneous weights.

Two networks share the weights J_l and differ in the activation:
- "sign": S_l = sgn(J_l S_{l-1} / sqrt(N_{l-1})), the paper's test network (sgn(0) := +1);
- "tanh": S_l = tanh(J_l S_{l-1}), the map the Hamiltonian itself asks each layer to satisfy.
On small runs the two can disagree a lot, so both are reported. `forward` also takes one
activation per hidden layer, for networks that switch from one to the other at some layer.
Two readouts compare the output layer's local field with the +/-1 labels: "argmax" (one-hot
class labels such as the MNIST digits: the predicted class is the argmax of the field, index 0
for (+1, -1)) and "sign" (labels that are any +/-1 pattern, such as a teacher's outputs: every
output neuron's sign is a prediction, sgn(0) := +1).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics.functional.classification import multiclass_accuracy

from tdlm_lightning.physics.state import TdlmState

ACTIVATIONS = ("sign", "tanh")
READOUTS = ("argmax", "sign")


def _activate(field: Tensor, activation: str, fan_in: int) -> Tensor:
    if activation == "sign":
        # The 1/sqrt(N_{l-1}) of Appendix D cannot change a sign; it is kept for fidelity.
        return torch.where(field / math.sqrt(fan_in) >= 0, 1.0, -1.0).to(field.dtype)
    if activation == "tanh":
        return torch.tanh(field)
    raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}")


def forward(state: TdlmState, images: Tensor, activation: str | Sequence[str]) -> tuple[list[Tensor], Tensor]:
    """Hidden representations [R, M, N] for l = 1..L-1 and the output local field [R, M, N_L].

    `activation` is one name for every hidden layer, or a sequence of L-1 names, one per layer.
    """
    R = state.J_in.shape[0]
    layers = state.weight_layers()
    activations = [activation] * (len(layers) - 1) if isinstance(activation, str) else list(activation)
    if len(activations) != len(layers) - 1:
        raise ValueError(f"activation needs one name per hidden layer ({len(layers) - 1}), got {len(activations)}")
    x = images.expand(R, -1, -1)
    hidden = []
    for J, name in zip(layers[:-1], activations):
        x = _activate(torch.bmm(x, J.transpose(1, 2)), name, J.shape[-1])
        hidden.append(x)
    return hidden, torch.bmm(x, state.J_out.transpose(1, 2))


def accuracy(
    state: TdlmState, images: Tensor, labels: Tensor, activation: str | Sequence[str], readout: str = "argmax"
) -> Tensor:
    """Per-replica accuracy [R] of the feed-forward network on (images, +/-1 labels).

    "argmax": the share of images whose class (argmax of the field) is the label's; "sign": the
    share of (image, output neuron) pairs whose field has the label's sign.
    """
    _, field = forward(state, images, activation)
    if readout == "sign":
        return (torch.where(field >= 0, 1.0, -1.0).to(labels.dtype) == labels).flatten(1).to(field.dtype).mean(dim=1)
    if readout != "argmax":
        raise ValueError(f"readout must be one of {READOUTS}, got {readout!r}")
    predictions = field.argmax(dim=-1)
    targets = labels.argmax(dim=-1).expand_as(predictions)
    return multiclass_accuracy(
        predictions, targets, num_classes=labels.shape[-1], average="micro", multidim_average="samplewise"
    )
