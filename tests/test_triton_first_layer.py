"""The first layer's split bf16 products (`SplitFirstLayer`), run in Triton's interpreter on CPU
(`test_the_split_products_pass_in_the_interpreter` reruns this file there), and on a CUDA
device where there is one: exact where float32 arithmetic is exact, a float32 GEMM's rounding
elsewhere, and only for images exact in bfloat16.

The error bound: each output is a float32 sum of at most 3K exact products (3 pieces per pixel
or image, over K pixels for the fields or K images for the gradient), in some order; any such
sum is within gamma_3K sum |terms| of the exact one, gamma_n = n u / (1 - n u), with u = 2^-24 for
round-to-nearest additions and 2^-23 for adders that truncate (tensor cores may). The pieces of
x share its sign, so sum |terms| is |J| |S_0|^T (or |d| |S_0|). The tests take u = 2^-23: the
bound holds for every order and adder, and it cannot see a missing piece, which the one-hot
images' exact results do.
"""

from __future__ import annotations

import pytest
import torch

from conftest import TRITON_DEVICE as DEVICE
from conftest import needs_triton, rerun_in_interpreter, reruns_in_interpreter
from tdlm_lightning.physics.first_layer import SplitFirstLayer, first_layer
from tdlm_lightning.physics.hamiltonian import DenseFirstLayer

TRUNCATING_U = 2.0**-23
NEAREST_U = 2.0**-24


def gamma(n: int, u: float) -> float:
    """gamma_n: a float32 sum with n additions is within gamma_n sum |terms| of the exact sum."""
    return n * u / (1 - n * u)


@reruns_in_interpreter
def test_the_split_products_pass_in_the_interpreter():
    rerun_in_interpreter(__file__)


def _images(n_images: int, n_input: int, kind: str, band: bool, seed: int = 0) -> torch.Tensor:
    """Random pixels, +/-1 ("pm1") or 0/1 ("01"); with ``band`` the first fifth are +1 in every image
    and the next twentieth the other value (constant pixels, as MNIST's border)."""
    pixels = (torch.rand(n_images, n_input, generator=torch.Generator().manual_seed(seed)) > 0.5).float()
    if band:
        pixels[:, : n_input // 5] = 1.0
        pixels[:, n_input // 5: n_input // 4] = 0.0
    return (pixels * 2 - 1 if kind == "pm1" else pixels).to(DEVICE)


def _full_mantissas(*shape: int, seed: int) -> torch.Tensor:
    """Float32 values with all 24 significant bits random, of magnitudes 2^-40 .. 2^40."""
    g = torch.Generator().manual_seed(seed)
    mantissa = 1.0 + torch.randint(0, 2**23, shape, generator=g).double() / 2**23
    sign = torch.where(torch.rand(shape, generator=g) > 0.5, 1.0, -1.0).double()
    return (sign * mantissa * 2.0 ** torch.randint(-40, 41, shape, generator=g).double()).float().to(DEVICE)


def _products(layer, J: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    fields = layer.fields(J, torch.full((J.shape[0], d.shape[1]), float("nan"), device=DEVICE))
    gradient = torch.full_like(J, float("nan"))
    layer.weight_gradient(d, gradient)
    return fields.cpu(), gradient.cpu()


@needs_triton
@pytest.mark.parametrize("rows", [10, 70])
def test_one_hot_images_give_j_and_d_bit_for_bit(rows):
    """Image m has one 1, at pixel p(m), each pixel in one image at most (the rest constant 0): the
    fields are J[:, p(m)] and the gradient's column p(m) is d[:, m], exact in float32, so the three
    pieces must hold all 24 bits of every J and d."""
    n_images, n_input = 45, 100
    hot = torch.randperm(n_input, generator=torch.Generator().manual_seed(1))[:n_images]
    images = torch.zeros(n_images, n_input)
    images[torch.arange(n_images), hot] = 1.0
    J, d = _full_mantissas(rows, n_input, seed=2), _full_mantissas(rows, n_images, seed=3)
    fields, gradient = _products(SplitFirstLayer(images.to(DEVICE)), J, d)
    assert torch.equal(fields, J.cpu()[:, hot])
    expected = torch.zeros(rows, n_input)
    expected[:, hot] = d.cpu()
    assert torch.equal(gradient, expected)


@needs_triton
@pytest.mark.parametrize("rows, n_images, n_input, kind, band", [
    (10, 200, 784, "pm1", True),    # MNIST's N0, one replica of width 10
    (20, 77, 100, "01", True),      # M not a multiple of any tile
    (70, 130, 40, "pm1", False),    # the 64-row tile and a ragged second one; no constant pixel
    (20, 1, 30, "01", False),       # one image: every pixel constant
])
def test_the_split_products_are_float32_gemms(rows, n_images, n_input, kind, band):
    images = _images(n_images, n_input, kind, band)
    g = torch.Generator().manual_seed(4)
    J = (torch.rand(rows, n_input, generator=g) * 2 - 1).to(DEVICE)
    d = torch.randn(rows, n_images, generator=g).to(DEVICE)
    fields, gradient = _products(SplitFirstLayer(images), J, d)
    S, J, d = images.cpu().double(), J.cpu().double(), d.cpu().double()
    for got, exact, scale, K, single in ((fields, J @ S.T, J.abs() @ S.abs().T, n_input, J.float() @ S.float().T),
                                         (gradient, d @ S, d.abs() @ S.abs(), n_images, d.float() @ S.float())):
        bound = gamma(3 * K, TRUNCATING_U) * scale
        assert ((got.double() - exact).abs() <= bound).all()
        # torch.mm in float32: within its own round-to-nearest bound of the exact product.
        assert ((got.double() - single.double()).abs() <= bound + gamma(K, NEAREST_U) * scale).all()
        if DEVICE == "cpu" and K > 1:
            # The interpreter's dot adds in IEEE float32, as torch.mm: an error of the same size (3K
            # terms instead of K), where a split without its lowest piece leaves up to 2^-16 |x| a term.
            assert (got.double() - exact).abs().max() <= 3 * (single.double() - exact).abs().max()


@needs_triton
def test_only_float32_images_exact_in_bfloat16_are_split():
    images = _images(8, 12, "pm1", band=False)
    assert isinstance(first_layer(images, 5), SplitFirstLayer)
    assert isinstance(first_layer(images.double(), 5), DenseFirstLayer)
    assert isinstance(first_layer(_images(8, 12, "01", band=True), 5), SplitFirstLayer)
    grey = images.clone()
    grey[3, 5] = 0.3
    nan = images.clone()
    nan[6, 2] = float("nan")
    for bad, message in ((grey, "image 3, pixel 5 is 0.3"), (nan, "image 6, pixel 2 is nan"),
                         (images.double(), "float32")):
        with pytest.raises(ValueError, match=message):
            SplitFirstLayer(bad)
        assert isinstance(first_layer(bad, 5), DenseFirstLayer)
    layer = SplitFirstLayer(images)
    with pytest.raises(ValueError, match=r"J \(5, 11\) and out \(5, 8\) do not fit the images' N0 = 12, M = 8"):
        layer.fields(torch.zeros(5, 11, device=DEVICE), torch.zeros(5, 8, device=DEVICE))
    with pytest.raises(ValueError, match="N0 = 12, M = 8"):
        layer.weight_gradient(torch.zeros(5, 9, device=DEVICE), torch.zeros(5, 12, device=DEVICE))
