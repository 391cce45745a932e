"""Why the sign network fails where the tanh network generalises, measured layer by layer.

    python studies/sign_network.py RUN_DIR [RUN_DIR ...] [--checkpoint last|before_t_w]

Loads each run's checkpoint and the run's own data split, and propagates the test images
through both test networks with the same weights J_l. Per layer l it prints:

- ``agree``: the fraction of hidden units whose sign is the same in both networks,
  sgn(x_l^tanh) == x_l^sign;
- ``|h|<0.1``: the fraction of the tanh network's local fields |J_l x_{l-1}| below 0.1, where a
  sign is decided by a small field;
- ``r_tanh``, ``r_sign``: how strongly the layer carries the label in each network: the largest
  correlation over the layer's units between a unit and the label sigma = +/-1 (signed, taken at
  the unit where |r| is largest in the tanh network), so that opposite signs show a flip;
- ``A_from_l``: the accuracy of the hybrid network that uses tanh up to layer l-1 and sign from
  layer l on (A_from_1 is the sign network, A_from_L the tanh network), which locates the layer
  where the sign network loses or inverts the label;
- ``S2``: the machine's own <S_l^2> on its training images (collapsed layers have small S2), and
  ``consistent``: the fraction of its training spins with sgn(S_l) == sgn(J_l S_{l-1}), i.e.
  whether its learned representation is one a sign network can follow.

Each replica ends with the layer whose binarisation costs the most accuracy (the largest
A_from_{l+1} - A_from_l).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from torch import Tensor

from tdlm_lightning.data import load_binary_mnist
from tdlm_lightning.io.run_dir import RunDir
from tdlm_lightning.physics.feedforward import forward
from tdlm_lightning.physics.state import TdlmState

SMALL_FIELD = 0.1
NO_COST = 0.01  # accuracy steps below this are 4 test images of 400: not a layer's effect


def load_run(path: Path, checkpoint: str) -> tuple[TdlmState, object, dict]:
    """The run's state from its checkpoint, its data split and its config."""
    run = RunDir(path)
    config = json.loads(run.run_info.read_text())["config"]
    ckpt_path = run.last_checkpoint if checkpoint == "last" else run.before_spawn_checkpoint
    weights = torch.load(ckpt_path, map_location="cpu", weights_only=False)["state_dict"]
    state = TdlmState(*(weights[name].double() for name in TdlmState._fields))
    d = config["data"]
    data = load_binary_mnist(d["source"], n_train=d["n_train"], n_test=d["n_test"], digits=tuple(d["digits"]),
                             seed=config["seed"], root=d["root"], dtype=torch.float64)
    return state, data, config


def hybrid_activations(depth: int, sign_from: int) -> list[str]:
    """The hidden activations of the network with tanh before layer ``sign_from`` and sign from it on
    (layers counted from 1; ``sign_from = 1`` is the sign network, ``depth`` the tanh network)."""
    return ["tanh" if l < sign_from else "sign" for l in range(1, depth)]


def local_fields(state: TdlmState, images: Tensor, hidden: list[Tensor]) -> list[Tensor]:
    """The local fields J_l x_{l-1} [R, M, N_l] of every layer, l = 1..L, of a propagated network."""
    inputs = [images.expand(state.J_in.shape[0], -1, -1), *hidden]
    return [torch.bmm(x, J.transpose(1, 2)) for x, J in zip(inputs, state.weight_layers())]


def exact_accuracy(output_field: Tensor, labels: Tensor) -> Tensor:
    """The argmax accuracy [R] in float64, so that a printed 3-digit value is the exact share of
    images (torchmetrics' float32 rounds some shares k/400 the other way)."""
    return (output_field.argmax(-1) == labels.argmax(-1)).double().mean(-1)


def label_correlation(x: Tensor, sigma: Tensor) -> Tensor:
    """Pearson correlation [R, N] of each unit of x [R, M, N] with sigma [M]."""
    xc = x - x.mean(1, keepdim=True)
    sc = sigma - sigma.mean()
    return (xc * sc[None, :, None]).mean(1) / (xc.std(1, unbiased=False) * sc.std(unbiased=False) + 1e-300)


def report(path: Path, checkpoint: str) -> None:
    state, data, config = load_run(path, checkpoint)
    weights = state.weight_layers()
    L = len(weights)
    images, labels = data.test_images, data.test_labels
    sigma = labels[:, 0] - labels[:, 1]  # +1 for the first digit, -1 for the second
    networks = [forward(state, images, hybrid_activations(L, k)) for k in range(1, L + 1)]
    sign_hidden, tanh_hidden = networks[0][0], networks[-1][0]  # sign from layer 1; tanh throughout
    tanh_fields = local_fields(state, images, tanh_hidden)
    hybrid_acc = [exact_accuracy(field, labels) for _, field in networks]
    m = config["machine"]
    print(f"{path}: M={config['data']['n_train']} N={m['width']} L={L} T={config['dynamics']['temperature']} "
          f"friction={config['dynamics']['friction']} checkpoint={checkpoint} replicas={weights[0].shape[0]}")
    train_spins = [data.train_images.T.expand(weights[0].shape[0], -1, -1), *state.spin_layers()]
    for r in range(weights[0].shape[0]):
        print(f"  replica {r}: test accuracy sign {hybrid_acc[0][r]:.3f}, tanh {hybrid_acc[-1][r]:.3f}")
        print("     l  agree  |h|<0.1  r_tanh  r_sign  A_from_l    S2  consistent")
        for l in range(1, L + 1):
            small = (tanh_fields[l - 1][r].abs() < SMALL_FIELD).double().mean()
            line = f"    {l:2d}  {'':5}  {small:7.3f}  {'':6}  {'':6}  {hybrid_acc[l - 1][r]:8.3f}"
            if l < L:
                agree = (torch.sign(tanh_hidden[l - 1][r]) == sign_hidden[l - 1][r]).double().mean()
                r_t = label_correlation(tanh_hidden[l - 1][r:r + 1], sigma)[0]
                r_s = label_correlation(sign_hidden[l - 1][r:r + 1], sigma)[0]
                best = r_t.abs().argmax()
                S = state.spin_layers()[l - 1][r]
                consistent = (torch.sign(S) == torch.sign(weights[l - 1][r] @ train_spins[l - 1][r])).double().mean()
                line = (f"    {l:2d}  {agree:5.3f}  {small:7.3f}  {r_t[best]:+6.3f}  {r_s[best]:+6.3f}  "
                        f"{hybrid_acc[l - 1][r]:8.3f}  {S.pow(2).mean():5.3f}  {consistent:10.3f}")
            print(line)
        jumps = [hybrid_acc[k][r] - hybrid_acc[k - 1][r] for k in range(1, L)]
        k = max(range(1, L), key=lambda i: jumps[i - 1])
        if jumps[k - 1] < NO_COST:
            print(f"    no layer's binarisation costs more than {NO_COST} in accuracy")
            continue
        print(f"    binarising layer {k}'s output costs the most: A_from_{k} = {hybrid_acc[k - 1][r]:.3f} against "
              f"A_from_{k + 1} = {hybrid_acc[k][r]:.3f}; layer {k} has S2 = {state.spin_layers()[k - 1][r].pow(2).mean():.3f} "
              f"and {(tanh_fields[k - 1][r].abs() < SMALL_FIELD).double().mean():.2f} of its fields below {SMALL_FIELD}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--checkpoint", choices=("last", "before_t_w"), default="last")
    args = parser.parse_args()
    for path in args.runs:
        report(path, args.checkpoint)


if __name__ == "__main__":
    main()
